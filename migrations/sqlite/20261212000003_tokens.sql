-- API tokens. Only the SHA-256 of a token is stored: the token itself is shown once, when it is
-- created, and cannot be recovered from the database. A revoked token keeps its row (so
-- `token list` can say when) and stops matching at once: every request looks it up.
CREATE TABLE tokens (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL,
    scope       TEXT NOT NULL CHECK (scope IN ('read', 'admin')),
    hash        TEXT NOT NULL UNIQUE,   -- hex SHA-256 of the whole token
    created_at  INTEGER NOT NULL,
    revoked_at  INTEGER
);
