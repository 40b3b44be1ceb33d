-- Stable encodings, step 2 of 2: every row's BLOBs were filled from its JSON by the
-- coordinator's conversion after 20261218100000_protobuf_columns (which refuses to go on
-- while any row is left unconverted), so the serde JSON columns go. DROP COLUMN rewrites
-- each table once; run VACUUM afterwards to return the freed pages to the file system.
ALTER TABLE batches DROP COLUMN settings_json;
ALTER TABLE scene_scenarios DROP COLUMN scenario_json;
ALTER TABLE combination_results DROP COLUMN metrics_json;
