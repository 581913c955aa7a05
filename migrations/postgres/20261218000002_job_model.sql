-- The detector a job needs, by name (NULL: the workers' default). A job with boxes from topics
-- that names one takes its class names.
-- A worker claims only jobs and parts whose detector it offers, so a job naming a model one
-- worker has is never failed by another that lacks it.
ALTER TABLE jobs ADD COLUMN model TEXT;
UPDATE jobs SET model = (config::jsonb -> 'detector' ->> 'model');
