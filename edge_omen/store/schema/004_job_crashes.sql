-- Catalog schema version 4: how many times in a row a job's trainer died without saying why.
ALTER TABLE jobs ADD COLUMN crashes INTEGER NOT NULL DEFAULT 0;  -- reset when a trainer stops as asked
