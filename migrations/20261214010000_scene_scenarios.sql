-- Scenario windows move out of `scenes` into a table of their own. A window is about 1 MB of
-- JSON, written once at submit and read once per coordinator run (to build the scene's lease
-- template), while its scene row is updated on every lease grant and shard completion. SQLite
-- rewrites a whole record on UPDATE, overflow pages included, so with the window inline each
-- of those small updates read and wrote ~1 MB (WAL writes, page reads, checksums): about an
-- eighth of all CPU time in a 2-worker `up` run.
CREATE TABLE scene_scenarios (
    scene_id      INTEGER PRIMARY KEY REFERENCES scenes (id) ON DELETE CASCADE,
    -- The scenario window (drfsearch_sim::scenario::Scenario as JSON), sent inline in leases.
    scenario_json TEXT NOT NULL
);

INSERT INTO scene_scenarios (scene_id, scenario_json) SELECT id, scenario_json FROM scenes;

ALTER TABLE scenes DROP COLUMN scenario_json;
