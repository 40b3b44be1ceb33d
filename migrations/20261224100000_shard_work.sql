-- What each shard's unroll did, as its worker reported it with the results (NULL until then,
-- and for shards done before this migration), and how far a leased shard has got by its
-- heartbeats.
ALTER TABLE shards ADD COLUMN combination_steps INTEGER;
ALTER TABLE shards ADD COLUMN worlds_stepped INTEGER;
ALTER TABLE shards ADD COLUMN policy_calls INTEGER;
-- Wall-clock milliseconds of the unroll on the worker.
ALTER TABLE shards ADD COLUMN compute_ms INTEGER;
-- The furthest combination-step count a heartbeat reported for the current lease, and when it
-- last grew (set when the shard is leased): a lease whose progress stops growing for the
-- coordinator's stall timeout is revoked.
ALTER TABLE shards ADD COLUMN progress_steps INTEGER NOT NULL DEFAULT 0;
ALTER TABLE shards ADD COLUMN progress_ms INTEGER;

DROP VIEW batch_summary;
-- Dashboard view: one row per batch with its progress and the work its done shards reported.
CREATE VIEW batch_summary AS
SELECT
    b.id AS batch_id,
    b.label,
    b.status,
    b.policy_version,
    b.agents,
    b.steps,
    b.total_combinations,
    (SELECT COALESCE(SUM(s.done_combinations), 0) FROM scenes s WHERE s.batch_id = b.id)
        AS done_combinations,
    (SELECT COUNT(*) FROM scenes s WHERE s.batch_id = b.id) AS scenes,
    (SELECT COUNT(*) FROM scenes s WHERE s.batch_id = b.id AND s.status = 'complete')
        AS scenes_complete,
    (SELECT COUNT(*) FROM scenes s WHERE s.batch_id = b.id AND s.status = 'failed')
        AS scenes_failed,
    (SELECT COUNT(*) FROM shards h WHERE h.batch_id = b.id) AS shards,
    (SELECT COUNT(*) FROM shards h WHERE h.batch_id = b.id AND h.status = 'pending')
        AS shards_pending,
    (SELECT COUNT(*) FROM shards h WHERE h.batch_id = b.id AND h.status = 'leased')
        AS shards_leased,
    (SELECT COUNT(*) FROM shards h WHERE h.batch_id = b.id AND h.status = 'done')
        AS shards_done,
    (SELECT COUNT(*) FROM shards h WHERE h.batch_id = b.id AND h.status = 'failed')
        AS shards_failed,
    (SELECT COALESCE(SUM(h.combination_steps), 0) FROM shards h
        WHERE h.batch_id = b.id AND h.status = 'done') AS combination_steps,
    (SELECT COALESCE(SUM(h.worlds_stepped), 0) FROM shards h
        WHERE h.batch_id = b.id AND h.status = 'done') AS worlds_stepped,
    (SELECT COALESCE(SUM(h.policy_calls), 0) FROM shards h
        WHERE h.batch_id = b.id AND h.status = 'done') AS policy_calls,
    b.error,
    b.created_ms,
    b.updated_ms
FROM batches b;
