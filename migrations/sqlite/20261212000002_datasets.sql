-- Datasets: named sets of succeeded jobs with a seeded train/val split.
CREATE TABLE datasets (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    jobs        TEXT NOT NULL,   -- JSON: [job id, ...] in export order
    split       TEXT NOT NULL,   -- JSON: {"by": "frame" | "job", "val_fraction": f, "seed": n}
    created_at  INTEGER NOT NULL
);
