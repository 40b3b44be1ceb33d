-- Stable encodings, step 1 of 2: BLOB columns for the prost-encoded drfsearch.v1 messages
-- beside the serde JSON columns they replace. The JSON holds the serde form of Rust structs
-- (nalgebra vectors included), so renaming a field of a `sim` type made existing databases
-- unreadable; protobuf field numbers are the versioned contract instead.
--
-- SQL cannot decode the JSON, so the conversion itself is Rust: after this file the
-- coordinator fills every NULL BLOB from its JSON column (drfsearch_coordinator::store::
-- migrations::convert_json_columns, in chunks, each its own transaction, resumable), and only
-- then does 20261218100100_drop_json_columns remove the JSON. A coordinator stopped in between
-- resumes the conversion at its next start.

-- The resolved settings: drfsearch.v1.SearchSettings, every field explicit (what GetBatch
-- returns).
ALTER TABLE batches ADD COLUMN settings_pb BLOB;
-- How many of each scene's most critical combinations keep their per-frame series; NULL: all.
ALTER TABLE batches ADD COLUMN keep_series INTEGER CHECK (keep_series IS NULL OR keep_series > 0);

-- The scenario window: drfsearch.v1.Scenario, exactly what leases carry.
ALTER TABLE scene_scenarios ADD COLUMN scenario_pb BLOB;

-- drfsearch.v1.Metrics without its per-frame series (verdicts, collisions, failures,
-- distances), for every combination.
ALTER TABLE combination_results ADD COLUMN metrics_pb BLOB;
-- drfsearch.v1.Metrics holding only the per-frame series (displacement_error,
-- distance_to_reference, speed_difference, ego_risk); NULL where the batch's keep_series
-- dropped them. Decoding metrics_pb and merging series_pb gives the full message.
ALTER TABLE combination_results ADD COLUMN series_pb BLOB;
