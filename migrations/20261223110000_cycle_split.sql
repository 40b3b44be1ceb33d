-- The development cycle measured honestly: held-out validation windows that no round of a
-- lineage trains on, a control arm trained beside each child, and Table 2 on both kinds of
-- windows (README "The development cycle").

-- 1: a held-out validation window. It is searched like any other scene (its critical pick is
-- the searched policy's worst case there) but never becomes an augmentation job.
ALTER TABLE scenes ADD COLUMN holdout INTEGER NOT NULL DEFAULT 0 CHECK (holdout IN (0, 1));
-- The held-out scene a round's scene re-runs: its validation unrolls (the held-out scene's
-- critical combination, or its log replay) and the copies in the searches the round submits.
ALTER TABLE scenes ADD COLUMN validates_scene INTEGER REFERENCES scenes (id);
CREATE INDEX scenes_validates_scene ON scenes (validates_scene) WHERE validates_scene IS NOT NULL;

-- drfsearch.v1.CycleSettings of the batch's lineage (split, control arm, generations,
-- fine-tuning); NULL: rounds validate in-sample only and train no control.
ALTER TABLE batches ADD COLUMN cycle_pb BLOB;

-- A round publishes its child and, with a control arm, its control: one version of each.
ALTER TABLE policies ADD COLUMN arm TEXT NOT NULL DEFAULT 'child'
    CHECK (arm IN ('child', 'control'));
DROP INDEX policies_round;
CREATE UNIQUE INDEX policies_round ON policies (round_id, arm) WHERE round_id IS NOT NULL;
ALTER TABLE training_rounds ADD COLUMN control_version TEXT REFERENCES policies (version);

-- Training on a held-out scene is impossible, whatever the code above does: no augmentation job
-- for a held-out window, nor for any window sharing its dataset and scene with a held-out one
-- of the same batch (the split is by scene), and no scene changes sides after it is stored.
CREATE TRIGGER augmentation_jobs_never_held_out BEFORE INSERT ON augmentation_jobs
WHEN EXISTS (
    SELECT 1 FROM scenes js
    JOIN scenes hs ON hs.batch_id = js.batch_id AND hs.holdout = 1
        AND hs.scene_index = js.scene_index AND hs.dataset_path IS js.dataset_path
    WHERE js.id = NEW.scene_id
)
BEGIN
    SELECT RAISE(ABORT, 'a held-out validation scene never becomes an augmentation job');
END;
CREATE TRIGGER scenes_holdout_fixed BEFORE UPDATE OF holdout ON scenes
WHEN NEW.holdout IS NOT OLD.holdout
BEGIN
    SELECT RAISE(ABORT, 'a scene never changes between held-out and training');
END;

DROP VIEW policy_lineage;
CREATE VIEW policy_lineage AS
SELECT
    p.version,
    p.parent_version,
    p.round_id,
    p.arm,
    r.generation,
    (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = p.round_id) AS jobs_consumed,
    (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = p.round_id AND j.accepted = 1)
        AS demonstrations_accepted,
    (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = p.round_id AND j.accepted = 0)
        AS demonstrations_rejected,
    p.created_ms
FROM policies p
LEFT JOIN training_rounds r ON r.id = p.round_id;

-- The held-out windows of each round: the held-out scenes of the batches its jobs came from.
CREATE VIEW round_held_out AS
SELECT DISTINCT r.id AS round_id, h.id AS scene_id
FROM training_rounds r
JOIN augmentation_jobs j ON j.round_id = r.id
JOIN scenes js ON js.id = j.scene_id
JOIN scenes h ON h.batch_id = js.batch_id AND h.holdout = 1;

-- One result row per (round, windows, scenario kind, policy, window). `window_id` names the
-- searched window the row is about (the job's scene in-sample, the held-out scene otherwise),
-- so rows of two policies with the same round, windows, scenario and window_id are a pair.
-- Parent rows of held-out critical and own-critical windows are the held-out scene's searched
-- pick; in-sample parent critical rows are the job's searched pick.
DROP VIEW cycle_table;
DROP VIEW cycle_results;
CREATE VIEW cycle_results AS
SELECT
    r.id AS round_id,
    'in-sample' AS windows,
    'parent' AS policy,
    r.parent_version AS policy_version,
    'critical' AS scenario,
    j.scene_id AS window_id,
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
    r.id,
    'in-sample',
    CASE WHEN b.policy_version = r.child_version THEN 'child'
         WHEN b.policy_version = r.control_version THEN 'control' ELSE 'parent' END,
    b.policy_version,
    CASE WHEN s.log_replay = 1 THEN 'log-replay' ELSE 'critical' END,
    j.scene_id,
    j.id,
    c.cost, c.collision_front, c.collision_rear, c.collision_side, c.off_road,
    c.aggressive_driving, c.intervention,
    c.at_fault, c.at_fault_collisions, c.stopped_ego, c.stopped_track, c.active_front,
    c.active_rear, c.active_lateral
FROM training_rounds r
JOIN augmentation_jobs j ON j.round_id = r.id
JOIN scenes s ON s.validates_job = j.id
JOIN batches b ON b.id = s.batch_id AND b.round_id = r.id AND b.purpose = 'validation'
JOIN combination_results c ON c.scene_id = s.id
UNION ALL
SELECT
    h.round_id, 'held-out', 'parent', r.parent_version, k.kind, h.scene_id, NULL,
    c.cost, c.collision_front, c.collision_rear, c.collision_side, c.off_road,
    c.aggressive_driving, c.intervention,
    c.at_fault, c.at_fault_collisions, c.stopped_ego, c.stopped_track, c.active_front,
    c.active_rear, c.active_lateral
FROM round_held_out h
JOIN training_rounds r ON r.id = h.round_id
JOIN critical_picks p ON p.scene_id = h.scene_id
JOIN combination_results c ON c.scene_id = p.scene_id AND c.combination = p.combination
CROSS JOIN (SELECT 'critical' AS kind UNION ALL SELECT 'own-critical') k
UNION ALL
SELECT
    h.round_id,
    'held-out',
    CASE WHEN b.policy_version = r.child_version THEN 'child'
         WHEN b.policy_version = r.control_version THEN 'control' ELSE 'parent' END,
    b.policy_version,
    CASE WHEN s.log_replay = 1 THEN 'log-replay' ELSE 'critical' END,
    h.scene_id,
    NULL,
    c.cost, c.collision_front, c.collision_rear, c.collision_side, c.off_road,
    c.aggressive_driving, c.intervention,
    c.at_fault, c.at_fault_collisions, c.stopped_ego, c.stopped_track, c.active_front,
    c.active_rear, c.active_lateral
FROM round_held_out h
JOIN training_rounds r ON r.id = h.round_id
JOIN scenes s ON s.validates_scene = h.scene_id
JOIN batches b ON b.id = s.batch_id AND b.round_id = r.id AND b.purpose = 'validation'
JOIN combination_results c ON c.scene_id = s.id
UNION ALL
SELECT
    h.round_id,
    'held-out',
    CASE WHEN b.policy_version = r.child_version THEN 'child' ELSE 'control' END,
    b.policy_version,
    'own-critical',
    h.scene_id,
    NULL,
    c.cost, c.collision_front, c.collision_rear, c.collision_side, c.off_road,
    c.aggressive_driving, c.intervention,
    c.at_fault, c.at_fault_collisions, c.stopped_ego, c.stopped_track, c.active_front,
    c.active_rear, c.active_lateral
FROM round_held_out h
JOIN training_rounds r ON r.id = h.round_id
JOIN scenes s ON s.validates_scene = h.scene_id
JOIN batches b ON b.id = s.batch_id AND b.round_id = r.id AND b.purpose = 'search'
JOIN critical_picks p ON p.scene_id = s.id
JOIN combination_results c ON c.scene_id = p.scene_id AND c.combination = p.combination;

-- Table 2 for every round: per windows, scenario kind and policy, how many windows fail each
-- column (at_fault and the categories count only results that carry the classification).
CREATE VIEW cycle_table AS
SELECT
    x.round_id,
    r.parent_version,
    r.child_version,
    r.control_version,
    x.windows,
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
    COALESCE(SUM(x.active_lateral), 0) AS active_lateral,
    SUM(x.at_fault = 1 OR x.off_road = 1) AS at_fault_or_off_road
FROM cycle_results x
JOIN training_rounds r ON r.id = x.round_id
GROUP BY x.round_id, x.windows, x.scenario, x.policy;
