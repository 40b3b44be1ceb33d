-- A shard's lease starts its scene and its batch (pending -> running; statuses never go back).
-- Kept in the database so that granting leases is one statement, atomic on its own: a poll is
-- then a single round trip to SQLite while it holds the write lock.
CREATE TRIGGER shard_lease_starts_scene
AFTER UPDATE OF status ON shards
WHEN NEW.status = 'leased'
BEGIN
    UPDATE scenes SET status = 'running', updated_ms = NEW.updated_ms
    WHERE id = NEW.scene_id AND status = 'pending';
    UPDATE batches SET status = 'running', updated_ms = NEW.updated_ms
    WHERE id = NEW.batch_id AND status = 'pending';
END;
