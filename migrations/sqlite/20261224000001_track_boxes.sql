-- Boxes a track gave the sweeps where the detector missed its object (tracking.fill_gaps):
-- who made each box ('detector' or 'track'), and no camera and no 2D box for a track's.
-- SQLite cannot drop a NOT NULL, so the table is made again with the same rows.
CREATE TABLE boxes_v2 (
    job_id      TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    frame       INTEGER NOT NULL,
    instance    INTEGER NOT NULL,
    label       TEXT NOT NULL,
    score       REAL NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    length REAL NOT NULL, width REAL NOT NULL, height REAL NOT NULL,
    yaw REAL NOT NULL,
    num_points  INTEGER NOT NULL,
    camera      TEXT,
    x1 REAL, y1 REAL, x2 REAL, y2 REAL,
    track       INTEGER NOT NULL DEFAULT 0,
    vx REAL,
    vy REAL,
    quality     REAL,
    flags       TEXT NOT NULL DEFAULT '',
    source      TEXT NOT NULL DEFAULT 'detector',
    PRIMARY KEY (job_id, frame, instance)
);
INSERT INTO boxes_v2 (job_id, frame, instance, label, score, x, y, z, length, width, height, yaw,
                      num_points, camera, x1, y1, x2, y2, track, vx, vy, quality, flags)
    SELECT job_id, frame, instance, label, score, x, y, z, length, width, height, yaw,
           num_points, camera, x1, y1, x2, y2, track, vx, vy, quality, flags FROM boxes;
DROP TABLE boxes;
ALTER TABLE boxes_v2 RENAME TO boxes;
CREATE INDEX boxes_by_track ON boxes (job_id, track);
