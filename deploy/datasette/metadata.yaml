# Datasette metadata for the results database (deploy/compose.yaml): canned queries over the
# dashboard views documented in migrations/README.md. Datasette serves the file read-only;
# canned queries here are plain SELECTs (none is `write: true`).
title: drfsearch results
description: >-
  The coordinator's results database, read-only. Views: batch_summary,
  scene_critical_results, policy_metrics, policy_lineage, cycle_results, cycle_table
  (migrations/README.md).
databases:
  results:
    queries:
      batch_progress:
        title: Batch progress
        description: Every batch, newest first, with combinations done out of the total and its shards by status.
        sql: |-
          SELECT batch_id, label, status, policy_version, agents, steps,
                 done_combinations, total_combinations,
                 ROUND(100.0 * done_combinations / MAX(total_combinations, 1), 1) AS percent_done,
                 scenes, scenes_complete, scenes_failed,
                 shards_pending, shards_leased, shards_done, shards_failed, error,
                 datetime(created_ms / 1000, 'unixepoch') AS created
          FROM batch_summary
          ORDER BY created_ms DESC
          LIMIT 200
      critical_scenes:
        title: Critical scenes
        description: The critical combination of every complete scene, optionally of one batch (leave batch_id empty for all), most critical (lowest cost J) first.
        sql: |-
          SELECT batch_id, scene_id, dataset_path, scene_index, start_frame, policy_version,
                 combination, cost, distance, accidents, collision_front, collision_rear,
                 collision_side, off_road, aggressive_driving, intervention,
                 first_collision_frame, first_collision_track
          FROM scene_critical_results
          WHERE :batch_id = '' OR batch_id = :batch_id
          ORDER BY cost ASC, scene_id ASC
          LIMIT 500
      table2_per_policy:
        title: Table 2 per policy (cycle_table)
        description: The seed paper's Table 2 for every retrained version, parent and child, log-replay and critical rows (the cycle_table view).
        sql: |-
          SELECT child_version, parent_version, scenario, policy, policy_version, scenarios,
                 collision_front, collision_rear, collision_side, off_road,
                 aggressive_driving, interventions
          FROM cycle_table
          ORDER BY child_version, scenario DESC, policy DESC
      critical_metrics_per_policy:
        title: Critical-scenario verdicts per policy (policy_metrics)
        description: Per policy version, over the critical scenario of every complete scene searched against it.
        sql: |-
          SELECT * FROM policy_metrics ORDER BY policy_version
      policy_lineage:
        title: Policy lineage
        description: Every version with its parent, the round that published it, and the demonstrations it consumed.
        sql: |-
          SELECT version, parent_version, round_id, generation, jobs_consumed,
                 demonstrations_accepted, demonstrations_rejected,
                 datetime(created_ms / 1000, 'unixepoch') AS created
          FROM policy_lineage
          ORDER BY created_ms
