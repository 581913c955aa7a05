-- Review: a person's edits over a job's machine labels, in the order they were made. The
-- boxes table stays the machine's output; corrected labels are the boxes with these folded
-- over them (lidarlabel_worker::export::review::fold). A write names the revision it was made
-- on, and only the one made on the job's current revision is taken (concurrent reviewers).
CREATE TABLE corrections (
    job_id      TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    revision    INTEGER NOT NULL,      -- the job's review revision this edit made (1, 2, ...)
    seq         INTEGER NOT NULL,      -- order within the revision
    frame       INTEGER NOT NULL,
    instance    INTEGER NOT NULL,      -- the box's instance; an added box's new one; 0 for a frame
    action      TEXT NOT NULL CHECK (action IN ('accept', 'delete', 'change', 'add', 'mark_frame_reviewed')),
    label       TEXT,             -- the fields given (NULL: unchanged)
    x REAL, y REAL, z REAL, length REAL, width REAL, height REAL, yaw REAL,
    track       INTEGER,               -- an added box's track
    author      TEXT NOT NULL,
    created_at  INTEGER NOT NULL,
    PRIMARY KEY (job_id, revision, seq)
);
ALTER TABLE jobs ADD COLUMN review_revision INTEGER NOT NULL DEFAULT 0;
-- A dataset that exports only fully reviewed jobs (every frame marked reviewed).
ALTER TABLE datasets ADD COLUMN require_review INTEGER NOT NULL DEFAULT 0;
