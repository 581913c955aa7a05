-- Boxes a track gave the sweeps where the detector missed its object (tracking.fill_gaps):
-- who made each box ('detector' or 'track'), and no camera and no 2D box for a track's.
ALTER TABLE boxes ADD COLUMN source TEXT NOT NULL DEFAULT 'detector';
ALTER TABLE boxes ALTER COLUMN camera DROP NOT NULL;
ALTER TABLE boxes ALTER COLUMN x1 DROP NOT NULL;
ALTER TABLE boxes ALTER COLUMN y1 DROP NOT NULL;
ALTER TABLE boxes ALTER COLUMN x2 DROP NOT NULL;
ALTER TABLE boxes ALTER COLUMN y2 DROP NOT NULL;
