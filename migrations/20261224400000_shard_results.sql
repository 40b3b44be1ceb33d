-- Columnar results, step 1 of 2: one row per shard instead of one per combination. A row per
-- combination cost the coordinator a decode, 32 bound values, a row and an index entry for
-- every result; a shard's row is one INSERT of a few blobs whatever its size.
--
-- Rows of databases written before this migration are converted by the coordinator in Rust
-- after this file (drfsearch_coordinator::store::migrations::convert_combination_rows: each
-- done shard's rows become its shard_results row, in chunks, each its own transaction,
-- resumable), and only then does 20261224400100_combination_results_view replace the
-- combination_results table with a view of the same columns.
CREATE TABLE shard_results (
    shard_id          INTEGER PRIMARY KEY REFERENCES shards (id) ON DELETE CASCADE,
    scene_id          INTEGER NOT NULL REFERENCES scenes (id) ON DELETE CASCADE,
    -- The shard's range: [combination_start, combination_start + combinations).
    combination_start INTEGER NOT NULL,
    combinations      INTEGER NOT NULL CHECK (combinations > 0),
    -- drfsearch.v1.ShardColumns without `series`: every combination's cost terms, cost,
    -- verdicts, failures, collisions, contacts and distances, exactly as the worker sent them.
    columns_pb        BLOB NOT NULL,
    -- drfsearch.v1.ShardColumns with only `series`: the per-frame series of the combinations
    -- the batch's keep_series kept (NULL: none). Merged into columns_pb it gives the full
    -- columns.
    series_pb         BLOB,
    -- Per combination, in index order, a JSON array of its cost terms and verdicts (what the
    -- combination_results view reads): [distance, accidents, cost, failed, aggressive_driving,
    -- intervention, intervention_frame, first_collision_frame, first_collision_track,
    -- driven_distance, driven_distance_before_intervention, max_displacement,
    -- max_distance_to_reference, at_fault, at_fault_collisions, categories]. `failed` has bit
    -- (v - 1) set for each failing drfsearch.v1.Validator v, `categories` bit (c - 1) for each
    -- drfsearch.v1.CollisionCategory c that occurs; the at-fault entries are null for results
    -- stored before 20261223100000_at_fault.
    verdicts          TEXT NOT NULL,
    -- The shard's most critical combination (lowest cost, ties to the lowest index): the
    -- scene's critical pick is the least of its shards'.
    best_combination  INTEGER NOT NULL,
    best_cost         REAL NOT NULL,
    best_distance     REAL NOT NULL,
    best_accidents    INTEGER NOT NULL,
    created_ms        INTEGER NOT NULL
);
CREATE INDEX shard_results_scene ON shard_results (scene_id, combination_start);
