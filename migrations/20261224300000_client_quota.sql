-- The client that submitted a batch, for the per-client quota on unfinished combinations: the
-- first 16 bytes of a domain-separated SHA-256 of its `authorization` header (never the token
-- itself; every client without a token shares one key). NULL for the batches the coordinator
-- submits itself (training rounds) and for batches stored before this column existed.
ALTER TABLE batches ADD COLUMN client_key BLOB;
-- What the quota check sums on every submission: one client's unfinished batches.
CREATE INDEX batches_client_unfinished ON batches (client_key, total_combinations)
    WHERE status IN ('pending', 'running');
