-- drfsearch results database, version 1: the source of truth for batches, scenes, shards,
-- per-combination results, critical picks, augmentation jobs, policies and workers.
-- Times are milliseconds since the Unix epoch (coordinator clock); booleans are 0/1.
-- Connection settings (WAL, synchronous=NORMAL, busy_timeout, foreign_keys) are applied by the
-- coordinator on every connection, not here: journal_mode cannot change inside a transaction.

-- Registered policy versions. A row becomes visible only after its weights were verified.
CREATE TABLE policies (
    version         TEXT PRIMARY KEY NOT NULL,
    manifest_json   TEXT NOT NULL,
    weights_sha256  TEXT NOT NULL CHECK (length(weights_sha256) = 64),
    -- The weights themselves, or NULL when they live at weights_path.
    weights         BLOB,
    weights_path    TEXT,
    weights_bytes   INTEGER NOT NULL CHECK (weights_bytes >= 0),
    parent_version  TEXT REFERENCES policies (version),
    created_ms      INTEGER NOT NULL,
    CHECK (weights IS NOT NULL OR weights_path IS NOT NULL)
);

-- Worker processes that registered; last_seen_ms is refreshed by every poll.
CREATE TABLE workers (
    id               TEXT PRIMARY KEY NOT NULL,
    role             TEXT NOT NULL CHECK (role IN ('search', 'trainer')),
    capacity         INTEGER NOT NULL CHECK (capacity >= 1),
    name             TEXT NOT NULL DEFAULT '',
    protocol_version INTEGER NOT NULL,
    registered_ms    INTEGER NOT NULL,
    last_seen_ms     INTEGER NOT NULL
);

CREATE TABLE batches (
    id                 TEXT PRIMARY KEY NOT NULL,
    label              TEXT NOT NULL DEFAULT '',
    status             TEXT NOT NULL
                       CHECK (status IN ('pending', 'running', 'succeeded', 'failed', 'cancelled')),
    policy_version     TEXT NOT NULL REFERENCES policies (version),
    -- Client key for safe retries; the request's SHA-256 tells a retry from a different body.
    idempotency_key    TEXT UNIQUE,
    request_sha256     TEXT NOT NULL,
    -- The resolved search settings (drfsearch_coordinator::settings::BatchSettings as JSON).
    settings_json      TEXT NOT NULL,
    agents             INTEGER NOT NULL,
    steps              INTEGER NOT NULL,
    total_combinations INTEGER NOT NULL,
    error              TEXT,
    created_ms         INTEGER NOT NULL,
    updated_ms         INTEGER NOT NULL
);
CREATE INDEX batches_created ON batches (created_ms DESC, id DESC);

CREATE TABLE scenes (
    id                 INTEGER PRIMARY KEY,
    batch_id           TEXT NOT NULL REFERENCES batches (id) ON DELETE CASCADE,
    -- Position of the scene in the submitted batch.
    position           INTEGER NOT NULL,
    status             TEXT NOT NULL
                       CHECK (status IN ('pending', 'running', 'complete', 'failed', 'cancelled')),
    -- NULL for inline scenes.
    dataset_path       TEXT,
    scene_index        INTEGER NOT NULL,
    start_frame        INTEGER NOT NULL,
    -- The scenario window (drfsearch_sim::scenario::Scenario as JSON), sent inline in leases.
    scenario_json      TEXT NOT NULL,
    -- JSON array of the DRF agents' track ids, nearest first (bit i = agent i).
    agent_track_ids    TEXT NOT NULL,
    total_combinations INTEGER NOT NULL,
    done_combinations  INTEGER NOT NULL DEFAULT 0,
    error              TEXT,
    created_ms         INTEGER NOT NULL,
    updated_ms         INTEGER NOT NULL,
    UNIQUE (batch_id, position)
);

-- A range [combination_start, combination_end) of one scene's combinations: the unit of a lease.
CREATE TABLE shards (
    id                INTEGER PRIMARY KEY,
    scene_id          INTEGER NOT NULL REFERENCES scenes (id) ON DELETE CASCADE,
    batch_id          TEXT NOT NULL REFERENCES batches (id) ON DELETE CASCADE,
    combination_start INTEGER NOT NULL,
    combination_end   INTEGER NOT NULL CHECK (combination_end > combination_start),
    status            TEXT NOT NULL
                      CHECK (status IN ('pending', 'leased', 'done', 'failed', 'cancelled')),
    -- Leases granted so far (the current one included).
    attempts          INTEGER NOT NULL DEFAULT 0,
    lease_owner       TEXT,
    lease_deadline_ms INTEGER,
    last_error        TEXT,
    updated_ms        INTEGER NOT NULL
);
-- The lease query: oldest pending shard first.
CREATE INDEX shards_pending ON shards (id) WHERE status = 'pending';
-- The reaper: leases past their deadline.
CREATE INDEX shards_leased_deadline ON shards (lease_deadline_ms) WHERE status = 'leased';
CREATE INDEX shards_scene ON shards (scene_id, status);
CREATE INDEX shards_batch ON shards (batch_id, status);

-- One row per scene and combination (written idempotently: a shard reported twice is harmless).
-- The summary columns serve dashboards; metrics_json keeps every per-frame series.
CREATE TABLE combination_results (
    scene_id                INTEGER NOT NULL REFERENCES scenes (id) ON DELETE CASCADE,
    combination             INTEGER NOT NULL,
    -- Cost terms: summed Manhattan distance (m) and accidents; cost = J under the batch weights.
    distance                REAL NOT NULL,
    accidents               INTEGER NOT NULL,
    cost                    REAL NOT NULL,
    -- Raw validator verdicts (METRICS.md), 0/1.
    collision_front         INTEGER NOT NULL,
    collision_rear          INTEGER NOT NULL,
    collision_side          INTEGER NOT NULL,
    off_road                INTEGER NOT NULL,
    displacement_failed     INTEGER NOT NULL,
    passive_ego             INTEGER NOT NULL,
    aggressive_ego          INTEGER NOT NULL,
    aggressive_driving      INTEGER NOT NULL,
    -- The l5kit intervention validator name (e.g. 'collision_rear') and its frame, or NULL.
    intervention            TEXT,
    intervention_frame      INTEGER,
    first_collision_frame   INTEGER,
    first_collision_track   INTEGER,
    driven_distance         REAL NOT NULL,
    driven_distance_before_intervention REAL NOT NULL,
    max_displacement        REAL NOT NULL,
    max_distance_to_reference REAL NOT NULL,
    -- drfsearch_sim::metrics::Metrics as JSON (all per-frame series).
    metrics_json            TEXT NOT NULL,
    shard_id                INTEGER NOT NULL,
    created_ms              INTEGER NOT NULL,
    PRIMARY KEY (scene_id, combination)
);

-- The critical combination of each complete scene: argmin cost, ties to the lowest index.
CREATE TABLE critical_picks (
    scene_id    INTEGER PRIMARY KEY NOT NULL REFERENCES scenes (id) ON DELETE CASCADE,
    combination INTEGER NOT NULL,
    cost        REAL NOT NULL,
    distance    REAL NOT NULL,
    accidents   INTEGER NOT NULL,
    created_ms  INTEGER NOT NULL
);

-- Critical scenarios queued for the trainer (augmentation + retraining).
CREATE TABLE augmentation_jobs (
    id                TEXT PRIMARY KEY NOT NULL,
    scene_id          INTEGER NOT NULL UNIQUE REFERENCES scenes (id) ON DELETE CASCADE,
    combination       INTEGER NOT NULL,
    policy_version    TEXT NOT NULL REFERENCES policies (version),
    status            TEXT NOT NULL CHECK (status IN ('pending', 'leased', 'done', 'failed')),
    attempts          INTEGER NOT NULL DEFAULT 0,
    lease_owner       TEXT,
    lease_deadline_ms INTEGER,
    last_error        TEXT,
    created_ms        INTEGER NOT NULL,
    updated_ms        INTEGER NOT NULL
);
CREATE INDEX augmentation_jobs_pending ON augmentation_jobs (created_ms) WHERE status = 'pending';
CREATE INDEX augmentation_jobs_leased ON augmentation_jobs (lease_deadline_ms) WHERE status = 'leased';

-- Dashboard view: one row per batch with its progress.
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
    b.error,
    b.created_ms,
    b.updated_ms
FROM batches b;

-- Dashboard view: each complete scene's critical combination with its verdicts.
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
    r.driven_distance
FROM critical_picks p
JOIN scenes s ON s.id = p.scene_id
JOIN batches b ON b.id = s.batch_id
JOIN combination_results r ON r.scene_id = p.scene_id AND r.combination = p.combination;

-- Dashboard view in the layout of the seed paper's Table 2: per policy version, over the
-- critical scenario of every complete scene searched against it, how many have a front / rear /
-- side collision, go off-road (distance to the reference trajectory above its threshold) or
-- show aggressive driving. Raw (not intervention-processed) verdicts; a scene may count in
-- several columns.
CREATE VIEW policy_metrics AS
SELECT
    b.policy_version,
    COUNT(*) AS critical_scenes,
    SUM(r.collision_front) AS collisions_front,
    SUM(r.collision_rear) AS collisions_rear,
    SUM(r.collision_side) AS collisions_side,
    SUM(r.off_road) AS off_road,
    SUM(r.aggressive_driving) AS aggressive_driving,
    SUM(CASE WHEN r.intervention IS NOT NULL THEN 1 ELSE 0 END) AS interventions
FROM critical_picks p
JOIN scenes s ON s.id = p.scene_id
JOIN batches b ON b.id = s.batch_id
JOIN combination_results r ON r.scene_id = p.scene_id AND r.combination = p.combination
GROUP BY b.policy_version;
