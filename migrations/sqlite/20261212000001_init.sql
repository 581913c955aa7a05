-- The job store: bags, jobs and their results. Times are Unix milliseconds.

CREATE TABLE bags (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL,
    sha256      TEXT NOT NULL UNIQUE,
    size_bytes  INTEGER NOT NULL,
    format      TEXT NOT NULL,      -- mcap | tar | tar.gz | zip
    path        TEXT NOT NULL,      -- bag root relative to the data directory
    start_ns    INTEGER,
    end_ns      INTEGER,
    topics      TEXT NOT NULL,      -- JSON: [{name, type, count}]
    created_at  INTEGER NOT NULL
);

CREATE TABLE jobs (
    id                TEXT PRIMARY KEY,
    bag_id            TEXT NOT NULL,  -- a bag is deleted only when no queued or running job uses it
    config            TEXT NOT NULL,  -- JSON, the run config
    state             TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
    attempts          INTEGER NOT NULL DEFAULT 0,
    max_attempts      INTEGER NOT NULL,
    worker            TEXT,
    lease_until       INTEGER,
    cancel_requested  INTEGER NOT NULL DEFAULT 0,
    frames_done       INTEGER NOT NULL DEFAULT 0,
    frames_total      INTEGER,
    frames_per_second REAL,
    error             TEXT,
    summary           TEXT,           -- JSON, summary.json of the succeeded attempt
    result_dir        TEXT,           -- dataset of the succeeded attempt, relative to the data directory
    created_at        INTEGER NOT NULL,
    started_at        INTEGER,
    finished_at       INTEGER,
    updated_at        INTEGER NOT NULL
);
CREATE INDEX jobs_by_state ON jobs (state, created_at);
CREATE INDEX jobs_by_update ON jobs (updated_at);
CREATE INDEX jobs_by_bag ON jobs (bag_id);

CREATE TABLE frames (
    job_id        TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    frame         INTEGER NOT NULL,
    stamp_ns      INTEGER NOT NULL,
    num_points    INTEGER NOT NULL,
    num_labelled  INTEGER NOT NULL,
    num_removed   INTEGER NOT NULL,
    num_boxes     INTEGER NOT NULL,
    cameras       TEXT NOT NULL,     -- JSON: names of the cameras paired with the sweep
    decode_ms     REAL NOT NULL,
    detect_ms     REAL NOT NULL,
    fuse_ms       REAL NOT NULL,
    PRIMARY KEY (job_id, frame)
);

CREATE TABLE boxes (
    job_id      TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    frame       INTEGER NOT NULL,
    instance    INTEGER NOT NULL,
    label       TEXT NOT NULL,
    score       REAL NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    length REAL NOT NULL, width REAL NOT NULL, height REAL NOT NULL,
    yaw REAL NOT NULL,
    num_points  INTEGER NOT NULL,
    camera      TEXT NOT NULL,
    x1 REAL NOT NULL, y1 REAL NOT NULL, x2 REAL NOT NULL, y2 REAL NOT NULL,
    PRIMARY KEY (job_id, frame, instance)
);
