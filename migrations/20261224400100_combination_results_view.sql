-- Columnar results, step 2 of 2: every done shard's rows were converted into its shard_results
-- row by the coordinator after 20261224400000_shard_results, so the per-combination table
-- goes, and a view of the same name and columns takes its place: the dashboard views, the
-- Datasette queries and ad-hoc SQL read one row per combination as before. Rows of shards
-- that were not done (a report half-stored before a crash) go with the table: those shards
-- are leased again and report all their results at once.
DROP TABLE combination_results;

-- One row per stored combination, expanded from its shard's `verdicts` JSON.
CREATE VIEW combination_results AS
SELECT
    r.scene_id,
    r.combination_start + j.key AS combination,
    json_extract(j.value, '$[0]') AS distance,
    json_extract(j.value, '$[1]') AS accidents,
    json_extract(j.value, '$[2]') AS cost,
    (json_extract(j.value, '$[3]') >> 2) & 1 AS collision_front,
    (json_extract(j.value, '$[3]') >> 3) & 1 AS collision_rear,
    (json_extract(j.value, '$[3]') >> 4) & 1 AS collision_side,
    (json_extract(j.value, '$[3]') >> 1) & 1 AS off_road,
    json_extract(j.value, '$[3]') & 1 AS displacement_failed,
    (json_extract(j.value, '$[3]') >> 5) & 1 AS passive_ego,
    (json_extract(j.value, '$[3]') >> 6) & 1 AS aggressive_ego,
    json_extract(j.value, '$[4]') AS aggressive_driving,
    json_extract(j.value, '$[5]') AS intervention,
    json_extract(j.value, '$[6]') AS intervention_frame,
    json_extract(j.value, '$[7]') AS first_collision_frame,
    json_extract(j.value, '$[8]') AS first_collision_track,
    json_extract(j.value, '$[9]') AS driven_distance,
    json_extract(j.value, '$[10]') AS driven_distance_before_intervention,
    json_extract(j.value, '$[11]') AS max_displacement,
    json_extract(j.value, '$[12]') AS max_distance_to_reference,
    r.shard_id,
    r.created_ms,
    json_extract(j.value, '$[13]') AS at_fault,
    json_extract(j.value, '$[14]') AS at_fault_collisions,
    json_extract(j.value, '$[15]') & 1 AS stopped_ego,
    (json_extract(j.value, '$[15]') >> 1) & 1 AS stopped_track,
    (json_extract(j.value, '$[15]') >> 2) & 1 AS active_front,
    (json_extract(j.value, '$[15]') >> 3) & 1 AS active_rear,
    (json_extract(j.value, '$[15]') >> 4) & 1 AS active_lateral
FROM shard_results r, json_each(r.verdicts) j;

-- Scenes still open count only what is stored now.
UPDATE scenes SET done_combinations =
    (SELECT COALESCE(SUM(combinations), 0) FROM shard_results r WHERE r.scene_id = scenes.id)
WHERE status IN ('pending', 'running');
