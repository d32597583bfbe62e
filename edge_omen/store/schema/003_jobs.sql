-- Catalog schema version 3: the daemon's jobs (one incremental step per class or labels pack).
CREATE TABLE jobs (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    pack_id     TEXT NOT NULL REFERENCES packs (pack_id),
    state       TEXT NOT NULL CHECK (state IN ('queued', 'running', 'preempted', 'done', 'failed', 'cancelled')),
    phase       TEXT,                              -- pseudo_label, filter, replay_selection, stage1, stage2, gate, trial, commit
    progress    REAL NOT NULL DEFAULT 0,           -- within the phase, 0..1
    attempts    INTEGER NOT NULL DEFAULT 0,        -- trainer starts (preemptions and crashes included)
    pid         INTEGER,                           -- the trainer process while one runs it
    workdir     TEXT NOT NULL,                     -- checkpoints and intermediate files (resume)
    model       TEXT,                              -- the registry version it produced
    created_ns  INTEGER NOT NULL,
    updated_ns  INTEGER NOT NULL,
    result      TEXT                               -- JSON: gate, trial, buffer, timings, or the failure
);
CREATE INDEX jobs_by_state ON jobs (state, id);
