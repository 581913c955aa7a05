-- Tracks across sweeps: each box's track (unique over the bag; 0 for jobs labelled before
-- tracks existed) and its velocity over the ground in its sweep's LiDAR frame (NULL until the
-- track was seen twice).
ALTER TABLE boxes ADD COLUMN track INTEGER NOT NULL DEFAULT 0;
ALTER TABLE boxes ADD COLUMN vx REAL;
ALTER TABLE boxes ADD COLUMN vy REAL;
-- A track's boxes across frames (GET /api/v1/jobs/{id}/tracks/{track}).
CREATE INDEX boxes_by_track ON boxes (job_id, track);
