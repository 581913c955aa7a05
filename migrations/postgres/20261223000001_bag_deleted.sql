-- A job whose bag was deleted with ?force=true: its dataset stays, its exports that need the bag
-- (images, calibration, recorded messages) and the frame view's images do not.
ALTER TABLE jobs ADD COLUMN bag_deleted BIGINT NOT NULL DEFAULT 0;
-- Bags deleted before this column existed (a finished job's bag could be deleted freely).
UPDATE jobs SET bag_deleted = 1 WHERE bag_id NOT IN (SELECT id FROM bags);
