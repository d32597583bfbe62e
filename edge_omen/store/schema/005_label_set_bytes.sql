-- Catalog schema version 5: the size of each label-set file, so the quota counts what labels hold.
ALTER TABLE label_sets ADD COLUMN bytes INTEGER;  -- NULL in a catalog from before v5, until reconciliation measures it
