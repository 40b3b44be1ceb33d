-- Collisions the ego could have avoided: nuPlan's `no_ego_at_fault_collisions` classification
-- beside l5kit's collision sides (METRICS.md), one set of columns per result and in the views.
--
-- Results stored before this migration have no classification (their metrics_pb has no
-- contacts) and keep NULL in the new columns: the views' SUMs skip them, and `classified`
-- counts the rows that have one.

-- 0/1: some collision is the ego's fault (active front, stopped track, or active lateral with
-- the ego off its lane corridor).
ALTER TABLE combination_results ADD COLUMN at_fault INTEGER;
-- Tracks the ego collided with by its fault (each track once per unroll).
ALTER TABLE combination_results ADD COLUMN at_fault_collisions INTEGER;
-- 0/1 per nuPlan category: some collision of the unroll falls in it.
ALTER TABLE combination_results ADD COLUMN stopped_ego INTEGER;
ALTER TABLE combination_results ADD COLUMN stopped_track INTEGER;
ALTER TABLE combination_results ADD COLUMN active_front INTEGER;
ALTER TABLE combination_results ADD COLUMN active_rear INTEGER;
ALTER TABLE combination_results ADD COLUMN active_lateral INTEGER;

DROP VIEW scene_critical_results;
CREATE VIEW scene_critical_results AS
SELECT
    s.batch_id,
    s.id AS scene_id,
    s.position,
    s.dataset_path,
    s.scene_index,
    s.start_frame,
    s.agent_track_ids,
    b.policy_version,
    p.combination,
    r.cost,
    r.distance,
    r.accidents,
    r.collision_front,
    r.collision_rear,
    r.collision_side,
    r.off_road,
    r.aggressive_driving,
    r.intervention,
    r.first_collision_frame,
    r.first_collision_track,
    r.driven_distance,
    r.at_fault,
    r.at_fault_collisions,
    r.stopped_ego,
    r.stopped_track,
    r.active_front,
    r.active_rear,
    r.active_lateral
FROM critical_picks p
JOIN scenes s ON s.id = p.scene_id
JOIN batches b ON b.id = s.batch_id
JOIN combination_results r ON r.scene_id = p.scene_id AND r.combination = p.combination;

DROP VIEW policy_metrics;
CREATE VIEW policy_metrics AS
SELECT
    b.policy_version,
    COUNT(*) AS critical_scenes,
    SUM(r.collision_front) AS collisions_front,
    SUM(r.collision_rear) AS collisions_rear,
    SUM(r.collision_side) AS collisions_side,
    SUM(r.off_road) AS off_road,
    SUM(r.aggressive_driving) AS aggressive_driving,
    SUM(CASE WHEN r.intervention IS NOT NULL THEN 1 ELSE 0 END) AS interventions,
    COUNT(r.at_fault) AS classified,
    COALESCE(SUM(r.at_fault), 0) AS at_fault
FROM critical_picks p
JOIN scenes s ON s.id = p.scene_id
JOIN batches b ON b.id = s.batch_id
JOIN combination_results r ON r.scene_id = p.scene_id AND r.combination = p.combination
GROUP BY b.policy_version;

DROP VIEW cycle_table;
DROP VIEW cycle_results;
CREATE VIEW cycle_results AS
SELECT
    r.id AS round_id,
    'parent' AS policy,
    r.parent_version AS policy_version,
    'critical' AS scenario,
    j.id AS job_id,
    c.cost, c.collision_front, c.collision_rear, c.collision_side, c.off_road,
    c.aggressive_driving, c.intervention,
    c.at_fault, c.at_fault_collisions, c.stopped_ego, c.stopped_track, c.active_front,
    c.active_rear, c.active_lateral
FROM training_rounds r
JOIN augmentation_jobs j ON j.round_id = r.id
JOIN combination_results c ON c.scene_id = j.scene_id AND c.combination = j.combination
UNION ALL
SELECT
    r.id AS round_id,
    CASE WHEN b.policy_version = r.child_version THEN 'child' ELSE 'parent' END AS policy,
    b.policy_version,
    CASE WHEN s.log_replay = 1 THEN 'log-replay' ELSE 'critical' END AS scenario,
    j.id AS job_id,
    c.cost, c.collision_front, c.collision_rear, c.collision_side, c.off_road,
    c.aggressive_driving, c.intervention,
    c.at_fault, c.at_fault_collisions, c.stopped_ego, c.stopped_track, c.active_front,
    c.active_rear, c.active_lateral
FROM training_rounds r
JOIN augmentation_jobs j ON j.round_id = r.id
JOIN scenes s ON s.validates_job = j.id
JOIN batches b ON b.id = s.batch_id AND b.round_id = r.id AND b.purpose = 'validation'
JOIN combination_results c ON c.scene_id = s.id;

CREATE VIEW cycle_table AS
SELECT
    x.round_id,
    r.parent_version,
    r.child_version,
    x.scenario,
    x.policy,
    x.policy_version,
    COUNT(*) AS scenarios,
    SUM(x.collision_front) AS collision_front,
    SUM(x.collision_rear) AS collision_rear,
    SUM(x.collision_side) AS collision_side,
    SUM(x.off_road) AS off_road,
    SUM(x.aggressive_driving) AS aggressive_driving,
    SUM(x.intervention IS NOT NULL) AS interventions,
    COUNT(x.at_fault) AS classified,
    COALESCE(SUM(x.at_fault), 0) AS at_fault,
    COALESCE(SUM(x.at_fault_collisions), 0) AS at_fault_collisions,
    COALESCE(SUM(x.stopped_ego), 0) AS stopped_ego,
    COALESCE(SUM(x.stopped_track), 0) AS stopped_track,
    COALESCE(SUM(x.active_front), 0) AS active_front,
    COALESCE(SUM(x.active_rear), 0) AS active_rear,
    COALESCE(SUM(x.active_lateral), 0) AS active_lateral
FROM cycle_results x
JOIN training_rounds r ON r.id = x.round_id
GROUP BY x.round_id, x.scenario, x.policy;
