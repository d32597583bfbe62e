-- Catalog schema version 2: label packs. Documented in storage/catalog.md and storage/pack.md.
CREATE TABLE packs (
    pack_id     TEXT PRIMARY KEY,
    issuer      TEXT NOT NULL,                     -- key id of the signer
    version     INTEGER NOT NULL,
    kind        TEXT NOT NULL CHECK (kind IN ('base', 'class', 'labels')),
    state       TEXT NOT NULL CHECK (state IN ('ingesting', 'queued', 'running', 'done', 'failed')),
    classes     TEXT NOT NULL,                     -- JSON: the vehicle's classes once this pack is applied
    manifest    TEXT NOT NULL,                     -- the signed manifest, verbatim
    file_sha256 TEXT NOT NULL,                     -- of the pack file as received
    received_ns INTEGER NOT NULL,
    queued_ns   INTEGER,                           -- order of the daemon's queue
    result      TEXT                               -- JSON: what processing it did, or why it failed
);
CREATE INDEX packs_by_queue ON packs (state, queued_ns);

CREATE TABLE issuers (
    issuer          TEXT PRIMARY KEY,
    last_version    INTEGER NOT NULL,              -- versions only go up (rollback and replay protection)
    last_trusted_ns INTEGER NOT NULL               -- latest creation time seen in an accepted manifest
);

CREATE TABLE pack_rejections (
    file      TEXT NOT NULL,                       -- where it was quarantined
    code      TEXT NOT NULL,
    reason    TEXT NOT NULL,
    at_ns     INTEGER NOT NULL
);
