-- Training rounds: the closed development cycle (search -> augment -> retrain -> re-validate).
--
-- A round is the pending augmentation jobs of one policy version, leased to one trainer as a
-- unit; it publishes one child version. Its lease works like a shard's (deadline extended by
-- the trainer's polls, reaped when it passes, failed after the coordinator's max attempts).
-- When a round completes, the coordinator submits its re-validation batches, linked here.

CREATE TABLE training_rounds (
    id                TEXT PRIMARY KEY NOT NULL,
    parent_version    TEXT NOT NULL REFERENCES policies (version),
    -- 1 for jobs of a version searched by a user; the parent round's generation + 1 after.
    generation        INTEGER NOT NULL CHECK (generation >= 1),
    status            TEXT NOT NULL CHECK (status IN ('pending', 'leased', 'done', 'failed')),
    -- Leases granted so far (the current one included).
    attempts          INTEGER NOT NULL DEFAULT 0,
    lease_owner       TEXT,
    lease_deadline_ms INTEGER,
    last_error        TEXT,
    -- The version this round published (set by PublishPolicy naming the round).
    child_version     TEXT REFERENCES policies (version),
    created_ms        INTEGER NOT NULL,
    updated_ms        INTEGER NOT NULL,
    leased_ms         INTEGER,
    finished_ms       INTEGER
);
CREATE INDEX training_rounds_pending ON training_rounds (created_ms) WHERE status = 'pending';
CREATE INDEX training_rounds_leased ON training_rounds (lease_deadline_ms) WHERE status = 'leased';

-- A job belongs to at most one round; `accepted`/`rejection` are its outcome once the round is
-- done. The job-level lease columns of the first schema stay unused: the round holds the lease.
ALTER TABLE augmentation_jobs ADD COLUMN round_id TEXT REFERENCES training_rounds (id);
ALTER TABLE augmentation_jobs ADD COLUMN accepted INTEGER;
ALTER TABLE augmentation_jobs ADD COLUMN rejection TEXT;
CREATE INDEX augmentation_jobs_round ON augmentation_jobs (round_id);

-- The round that published a version: at most one version per round (publishing is
-- idempotent by round).
ALTER TABLE policies ADD COLUMN round_id TEXT REFERENCES training_rounds (id);
CREATE UNIQUE INDEX policies_round ON policies (round_id) WHERE round_id IS NOT NULL;

-- Batches the coordinator submitted for a round: 'validation' (critical and log-replay scenes
-- of the round's jobs) or 'search' (the child's fresh exhaustive search); NULL round for a
-- user's batch. `augment = 0`: complete scenes queue no augmentation job.
ALTER TABLE batches ADD COLUMN round_id TEXT REFERENCES training_rounds (id);
ALTER TABLE batches ADD COLUMN purpose TEXT NOT NULL DEFAULT 'search'
    CHECK (purpose IN ('search', 'validation'));
ALTER TABLE batches ADD COLUMN augment INTEGER NOT NULL DEFAULT 1;
CREATE INDEX batches_round ON batches (round_id) WHERE round_id IS NOT NULL;

-- A scene may unroll a listed subset of its combinations (JSON array of indices; NULL: all
-- 2^M) or the log alone (`log_replay = 1`: no DRF agents, one unroll as combination 0).
-- `validates_job`: the augmentation job whose critical scenario a validation scene re-runs.
ALTER TABLE scenes ADD COLUMN combinations TEXT;
ALTER TABLE scenes ADD COLUMN log_replay INTEGER NOT NULL DEFAULT 0;
ALTER TABLE scenes ADD COLUMN validates_job TEXT REFERENCES augmentation_jobs (id);
CREATE INDEX scenes_validates_job ON scenes (validates_job) WHERE validates_job IS NOT NULL;

-- Dashboard view: every version with where it came from.
CREATE VIEW policy_lineage AS
SELECT
    p.version,
    p.parent_version,
    p.round_id,
    r.generation,
    (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = p.round_id) AS jobs_consumed,
    (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = p.round_id AND j.accepted = 1)
        AS demonstrations_accepted,
    (SELECT COUNT(*) FROM augmentation_jobs j WHERE j.round_id = p.round_id AND j.accepted = 0)
        AS demonstrations_rejected,
    p.created_ms
FROM policies p
LEFT JOIN training_rounds r ON r.id = p.round_id;

-- One result row per (round, policy, scenario kind, job): the parent's critical row is the
-- searched result of the picked combination; the others come from the validation scenes.
CREATE VIEW cycle_results AS
SELECT
    r.id AS round_id,
    'parent' AS policy,
    r.parent_version AS policy_version,
    'critical' AS scenario,
    j.id AS job_id,
    c.cost, c.collision_front, c.collision_rear, c.collision_side, c.off_road,
    c.aggressive_driving, c.intervention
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
    c.aggressive_driving, c.intervention
FROM training_rounds r
JOIN augmentation_jobs j ON j.round_id = r.id
JOIN scenes s ON s.validates_job = j.id
JOIN batches b ON b.id = s.batch_id AND b.round_id = r.id AND b.purpose = 'validation'
JOIN combination_results c ON c.scene_id = s.id;

-- Dashboard view: the seed paper's Table 2 for every parent/child pair, as counts of the
-- round's critical scenarios with each failure (rows log-replay / critical x parent / child).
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
    SUM(x.intervention IS NOT NULL) AS interventions
FROM cycle_results x
JOIN training_rounds r ON r.id = x.round_id
GROUP BY x.round_id, x.scenario, x.policy;

-- Versions an operator asked to retrain now (`drfsearch retrain --policy V`), whatever the
-- round trigger; the request is consumed when the round is formed.
CREATE TABLE round_requests (
    policy_version TEXT PRIMARY KEY NOT NULL REFERENCES policies (version),
    requested_ms   INTEGER NOT NULL
);
