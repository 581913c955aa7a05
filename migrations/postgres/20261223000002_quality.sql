-- How far to trust a box: its quality (0-1; NULL for jobs labelled before the score existed)
-- and what the assessment found wrong, comma-separated ('' for nothing).
ALTER TABLE boxes ADD COLUMN quality DOUBLE PRECISION;
ALTER TABLE boxes ADD COLUMN flags TEXT NOT NULL DEFAULT '';
