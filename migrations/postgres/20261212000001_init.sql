-- The job store on PostgreSQL: the same tables as migrations/sqlite, with PostgreSQL's types
-- (BIGINT for every integer, DOUBLE PRECISION for every real). Times are Unix milliseconds.

CREATE TABLE bags (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL,
    sha256      TEXT NOT NULL UNIQUE,
    size_bytes  BIGINT NOT NULL,
    format      TEXT NOT NULL,      -- mcap | bag | db3 | tar | tar.gz | zip
    path        TEXT NOT NULL,      -- bag root relative to the data directory
    start_ns    BIGINT,
    end_ns      BIGINT,
    topics      TEXT NOT NULL,      -- JSON: [{name, type, count}]
    created_at  BIGINT NOT NULL
);

CREATE TABLE jobs (
    id                TEXT PRIMARY KEY,
    bag_id            TEXT NOT NULL,  -- a bag is deleted only when no queued or running job uses it
    config            TEXT NOT NULL,  -- JSON, the run config
    state             TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
    attempts          BIGINT NOT NULL DEFAULT 0,
    max_attempts      BIGINT NOT NULL,
    worker            TEXT,
    lease_until       BIGINT,
    cancel_requested  BIGINT NOT NULL DEFAULT 0,
    frames_done       BIGINT NOT NULL DEFAULT 0,
    frames_total      BIGINT,
    frames_per_second DOUBLE PRECISION,
    error             TEXT,
    summary           TEXT,           -- JSON, summary.json of the succeeded attempt
    result_dir        TEXT,           -- dataset of the succeeded attempt, relative to the data directory
    created_at        BIGINT NOT NULL,
    started_at        BIGINT,
    finished_at       BIGINT,
    updated_at        BIGINT NOT NULL
);
CREATE INDEX jobs_by_state ON jobs (state, created_at);
CREATE INDEX jobs_by_update ON jobs (updated_at);
CREATE INDEX jobs_by_bag ON jobs (bag_id);

CREATE TABLE frames (
    job_id        TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    frame         BIGINT NOT NULL,
    stamp_ns      BIGINT NOT NULL,
    num_points    BIGINT NOT NULL,
    num_labelled  BIGINT NOT NULL,
    num_removed   BIGINT NOT NULL,
    num_boxes     BIGINT NOT NULL,
    cameras       TEXT NOT NULL,     -- JSON: names of the cameras paired with the sweep
    decode_ms     DOUBLE PRECISION NOT NULL,
    detect_ms     DOUBLE PRECISION NOT NULL,
    fuse_ms       DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (job_id, frame)
);

CREATE TABLE boxes (
    job_id      TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    frame       BIGINT NOT NULL,
    instance    BIGINT NOT NULL,
    label       TEXT NOT NULL,
    score       DOUBLE PRECISION NOT NULL,
    x DOUBLE PRECISION NOT NULL, y DOUBLE PRECISION NOT NULL, z DOUBLE PRECISION NOT NULL,
    length DOUBLE PRECISION NOT NULL, width DOUBLE PRECISION NOT NULL, height DOUBLE PRECISION NOT NULL,
    yaw DOUBLE PRECISION NOT NULL,
    num_points  BIGINT NOT NULL,
    camera      TEXT NOT NULL,
    x1 DOUBLE PRECISION NOT NULL, y1 DOUBLE PRECISION NOT NULL,
    x2 DOUBLE PRECISION NOT NULL, y2 DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (job_id, frame, instance)
);
