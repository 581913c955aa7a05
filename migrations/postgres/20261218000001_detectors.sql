-- The detectors the workers offer, by name. A job config names a detector, never a file: an
-- API node accepts a name only when some worker has registered it here, and the worker that
-- claims the job maps the name to its own file. A worker registers its models when it starts;
-- sha256 is the model file's, so the API can say which model a name is without a path.
CREATE TABLE detectors (
    name           TEXT PRIMARY KEY,
    sha256         TEXT NOT NULL,
    registered_at  BIGINT NOT NULL
);
