-- Splitting one bag across workers: a job of `parts` > 1 is cut into parts (by the log times of
-- its sweeps) when first claimed; each part is claimed, leased and retried like a job, and the
-- job is assembled from its parts' datasets once all have succeeded.
ALTER TABLE jobs ADD COLUMN parts BIGINT NOT NULL DEFAULT 1;
-- The worker that cut the bag, and the bytes it read from the object store to do so.
ALTER TABLE jobs ADD COLUMN split_by TEXT;
ALTER TABLE jobs ADD COLUMN split_fetched_bytes BIGINT;

CREATE TABLE job_parts (
    job_id        TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    part          BIGINT NOT NULL,
    spec          TEXT NOT NULL,     -- JSON: the part's window, first frame and context messages
    first_frame   BIGINT NOT NULL,
    state         TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded')),
    attempts      BIGINT NOT NULL DEFAULT 0,
    worker        TEXT,              -- the holder while running; who did it once succeeded
    lease_until   BIGINT,
    frames_done   BIGINT NOT NULL DEFAULT 0,
    frames_total  BIGINT,
    fetched_bytes BIGINT,           -- read from the object store for this part (NULL: none)
    result_dir    TEXT,
    updated_at    BIGINT NOT NULL,
    PRIMARY KEY (job_id, part)
);
CREATE INDEX job_parts_by_state ON job_parts (state);
