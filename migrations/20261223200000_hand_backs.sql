-- Hand-backs: a worker that stops (SIGTERM, a scale-down, a rolling deploy) gives its leases
-- back unfinished. `attempts` keeps counting leases (with the owner it names a lease, so it
-- only grows); `handed_back` counts the leases that ended in a hand-back, which are no failed
-- attempts: a shard or round fails after `attempts - handed_back` reaches the coordinator's
-- max_attempts.
ALTER TABLE shards ADD COLUMN handed_back INTEGER NOT NULL DEFAULT 0;
ALTER TABLE training_rounds ADD COLUMN handed_back INTEGER NOT NULL DEFAULT 0;
