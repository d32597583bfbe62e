-- Catalog schema version 1. Documented in storage/catalog.md; applied by edge_omen/store/catalog.py.
CREATE TABLE sequences (
    id                TEXT PRIMARY KEY,            -- the sequence id from the file's metadata
    file              TEXT NOT NULL UNIQUE,        -- path relative to the store root
    content_sha256    TEXT,                        -- NULL while the sequence is being recorded
    bytes             INTEGER NOT NULL,
    start_ns          INTEGER NOT NULL,            -- first message; eviction goes oldest first
    end_ns            INTEGER NOT NULL,
    keyframes         INTEGER NOT NULL,
    source            TEXT NOT NULL CHECK (source IN ('sim', 'drive', 'pack', 'import')),
    cameras           TEXT NOT NULL,               -- JSON list of camera names
    classes           TEXT NOT NULL,               -- JSON object: class -> annotated boxes in the file
    annotated_classes TEXT NOT NULL,               -- JSON list: classes the file's annotations cover
    sim_version       TEXT,
    state             TEXT NOT NULL CHECK (state IN ('open', 'complete', 'deleting')),
    integrity         TEXT NOT NULL CHECK (integrity IN ('ok', 'recovered', 'missing', 'corrupt')),
    integrity_note    TEXT,                        -- what recovery lost, or why it is corrupt
    added_ns          INTEGER NOT NULL
);
CREATE INDEX sequences_by_start ON sequences (start_ns);
CREATE INDEX sequences_by_source ON sequences (source, start_ns);

CREATE TABLE pins (
    sequence_id TEXT NOT NULL REFERENCES sequences (id),
    reason      TEXT NOT NULL CHECK (reason IN ('replay', 'pack', 'validation', 'job', 'operator')),
    ref         TEXT NOT NULL DEFAULT '',          -- which buffer, pack or job holds the pin
    created_ns  INTEGER NOT NULL,
    PRIMARY KEY (sequence_id, reason, ref)
);

CREATE TABLE label_sets (
    sequence_id TEXT NOT NULL REFERENCES sequences (id),
    name        TEXT NOT NULL,                     -- e.g. "pseudo", "pack-<id>"
    version     INTEGER NOT NULL,                  -- 1, 2, ... per (sequence, name)
    file        TEXT NOT NULL UNIQUE,              -- path relative to the store root
    producer    TEXT NOT NULL,                     -- JSON: what made it (model, pack, thresholds)
    classes     TEXT NOT NULL,                     -- JSON list of the classes it labels
    boxes       INTEGER NOT NULL,
    created_ns  INTEGER NOT NULL,
    PRIMARY KEY (sequence_id, name, version)
);

CREATE TABLE alarms (
    name     TEXT PRIMARY KEY,                     -- e.g. "pins_exceed_quota"
    message  TEXT NOT NULL,
    since_ns INTEGER NOT NULL
);
