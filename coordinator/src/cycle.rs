//! The development cycle's coordinator side: a batch's held-out validation split, and what the
//! coordinator submits when a training round publishes its child.
//!
//! **The split** ([`check_cycle`]). A batch submitted with `CycleSettings` holds some of its
//! scenes out: every window of a scene from a named validation dataset, and a seeded share of
//! the other distinct scenes (dataset and scene index: windows of one scene are correlated, so
//! they go the same way). Held-out windows are searched like the others, so the searched
//! policy's critical pick of each is known, but they never become augmentation jobs (the store
//! and a trigger on `augmentation_jobs` both refuse) and trainers leave their scenes out of
//! their own training data.
//!
//! **Re-validation** ([`revalidate`]). The point of a round is a policy that handles critical
//! traffic better, so the child is measured on windows from batches stored with the searched
//! batch, never re-cut (inline and dataset scenes alike, bit for bit the same):
//! - *held-out* windows (when the batch has any): the parent's critical combination of each,
//!   re-unrolled by the child (and the control), its log replay by every policy, and each
//!   policy's own search of the window (the child's and the control's search batches; the
//!   parent's is the searched batch itself) — what a user searching the child sees;
//! - *in-sample* windows, the round's own jobs: the critical combination re-unrolled and the log
//!   replay, as the seed paper's Table 2 (labelled in-sample: the demonstrations came from them);
//! - the child's search of its training windows, whose critical picks become the next round's
//!   jobs while the lineage has generations left (`CycleSettings::generations`, at most
//!   `Config::max_generations`).
//!
//! With a control arm (trained from the same parent, iterations and seed without the critical
//! data) the control is validated on the same windows, so Table 2 compares child and control
//! window by window.
//!
//! Each batch has an idempotency key derived from the round, its purpose, its policy and the
//! searched batch, so running this twice for a round creates nothing new.

use std::collections::{BTreeMap, BTreeSet};

use drfsearch_proto::convert::Violations;
use drfsearch_proto::v1 as pb;

use crate::config::Config;
use crate::error::Result;
use crate::ids::{BatchId, PolicyVersion, RoundId};
use crate::service::lease::in_process_lease;
use crate::state::Coordinator;
use crate::store::batches::{BatchOrigin, BatchPurpose, NewBatch, NewScene};
use crate::store::policies::sha256_hex;
use crate::store::rounds::RoundJob;

/// Which scenes of a batch are held out, checked against the batch: `cycle` with its validation
/// datasets as the scenes store them (resolved by `resolve`, None when a path is unknown) and one
/// flag per scene. Every bad field is recorded in `v` under `cycle.`.
pub fn check_cycle(
    cycle: &pb::CycleSettings,
    cfg: &Config,
    scenes: &[NewScene],
    resolve: impl Fn(&str) -> Option<String>,
    v: &mut Violations,
) -> (pb::CycleSettings, Vec<bool>) {
    let mut out = cycle.clone();
    let f = cycle.validation_fraction;
    if !(0.0..=1.0).contains(&f) {
        v.push(
            "cycle.validation_fraction",
            format!("must be in [0, 1], got {f}"),
        );
    }
    match cycle.generations {
        Some(0) => v.push("cycle.generations", "must be at least 1"),
        Some(g) if g > cfg.max_generations => v.push(
            "cycle.generations",
            format!(
                "{g} is above this coordinator's limit of {} (--max-generations)",
                cfg.max_generations
            ),
        ),
        _ => {}
    }
    if let Some(ft) = &cycle.fine_tuning {
        if pb::FineTuningMode::try_from(ft.mode).is_err() {
            v.push(
                "cycle.fine_tuning.mode",
                format!("unknown fine-tuning mode {}", ft.mode),
            );
        }
        if let Some(x) = ft.critical_fraction
            && !(0.0..=1.0).contains(&x)
        {
            v.push(
                "cycle.fine_tuning.critical_fraction",
                format!("must be in [0, 1], got {x}"),
            );
        }
    }
    let mut datasets = Vec::with_capacity(cycle.validation_datasets.len());
    for (i, d) in cycle.validation_datasets.iter().enumerate() {
        let field = format!("cycle.validation_datasets[{i}]");
        match resolve(d) {
            Some(r) if scenes.iter().any(|s| s.dataset_path.as_deref() == Some(&r)) => {
                datasets.push(r)
            }
            Some(_) | None => v.push(field, "no scene of the batch comes from this dataset"),
        }
    }
    out.validation_datasets = datasets.clone();
    if !v.is_empty() {
        return (out, vec![false; scenes.len()]);
    }
    let key = |s: &NewScene| (s.dataset_path.clone(), s.scene_index);
    let named: BTreeSet<_> = scenes
        .iter()
        .filter(|s| {
            s.dataset_path
                .as_ref()
                .is_some_and(|p| datasets.contains(p))
        })
        .map(key)
        .collect();
    let rest: BTreeSet<_> = scenes
        .iter()
        .map(key)
        .filter(|k| !named.contains(k))
        .collect();
    let drawn = seeded_share(&rest, f, cycle.validation_seed);
    let held: BTreeSet<_> = named.union(&drawn).cloned().collect();
    let distinct = named.len() + rest.len();
    if (f > 0.0 || !datasets.is_empty()) && held.is_empty() {
        v.push(
            "cycle.validation_fraction",
            "the split leaves no validation scenes",
        );
    }
    if !held.is_empty() && held.len() == distinct {
        v.push(
            "cycle.validation_fraction",
            format!(
                "the split leaves no training scenes: all {distinct} distinct scenes are held out"
            ),
        );
    }
    let flags = scenes.iter().map(|s| held.contains(&key(s))).collect();
    (out, flags)
}

/// How many of `scenes` distinct scenes a validation fraction holds out: `round(fraction *
/// scenes)`, at least one when the fraction is above 0 (so a split never silently leaves no
/// validation scene), none at 0. All of them means no scene is left to train on.
pub fn held_out_count(scenes: usize, fraction: f64) -> usize {
    if fraction.is_nan() || fraction <= 0.0 || scenes == 0 {
        return 0;
    }
    ((fraction.min(1.0) * scenes as f64).round() as usize).clamp(1, scenes)
}

/// The `round(fraction * n)` scenes (at least one when the fraction is above 0) with the lowest
/// SHA-256 of (seed, dataset file name, scene index): the same scenes for the same seed whatever
/// their order, the other scenes of the batch or the folder the dataset sits in (a full path
/// would give another split, and so another child, in every temporary directory).
fn seeded_share(
    scenes: &BTreeSet<(Option<String>, u64)>,
    fraction: f64,
    seed: u64,
) -> BTreeSet<(Option<String>, u64)> {
    let k = held_out_count(scenes.len(), fraction);
    if k == 0 {
        return BTreeSet::new();
    }
    let mut ranked: Vec<(String, &(Option<String>, u64))> = scenes
        .iter()
        .map(|s| {
            let mut bytes = seed.to_le_bytes().to_vec();
            let name = s.0.as_deref().map_or("", |p| {
                std::path::Path::new(p)
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or(p)
            });
            bytes.extend_from_slice(name.as_bytes());
            bytes.push(0);
            bytes.extend_from_slice(&s.1.to_le_bytes());
            (sha256_hex(&bytes), s)
        })
        .collect();
    ranked.sort();
    ranked.into_iter().take(k).map(|(_, s)| s.clone()).collect()
}

/// A round's critical scenarios, one per job in job order, each as an in-process lease of its
/// one critical combination (the stored window, the DRF agents and the searched batch's
/// settings, [`in_process_lease`]): what `drfsearch cycle` unrolls with the parent and the child
/// to show a before/after, read as a worker reads a lease.
pub async fn round_case_leases(c: &Coordinator, round: &RoundId) -> Result<Vec<pb::ShardLease>> {
    let mut out = Vec::new();
    for j in c.store.round_jobs(round).await? {
        let range = j.combination..j.combination.saturating_add(1);
        out.push(in_process_lease(c, j.scene, range).await?);
    }
    Ok(out)
}

/// Submits round `round`'s re-validation and search batches for its published `child` (and
/// `control`, when the round trained one); returns their ids (validation first). Called before
/// the round is marked done, so a round reads `done` only once its batches exist.
pub async fn revalidate(
    c: &Coordinator,
    round: &RoundId,
    child: &PolicyVersion,
    control: Option<&PolicyVersion>,
) -> Result<Vec<BatchId>> {
    let r = c.store.round(round).await?;
    let child = child.clone();
    let jobs = c.store.round_jobs(round).await?;
    // A batch has one set of settings: jobs from several searched batches make one group each.
    let mut by_batch: BTreeMap<BatchId, Vec<RoundJob>> = BTreeMap::new();
    for j in jobs {
        by_batch.entry(j.batch.clone()).or_default().push(j);
    }
    let mut ids = Vec::new();
    for (searched, jobs) in &by_batch {
        let cycle = c.store.batch_cycle(searched).await?;
        let generations = cycle
            .as_ref()
            .and_then(|x| x.generations)
            .unwrap_or(c.config.max_generations)
            .min(c.config.max_generations);
        let augment_next = r.generation < generations;
        let held = c.store.held_out_windows(searched).await?;
        let mut validation = Vec::new();
        let mut parent_scenes = Vec::new();
        let mut search_scenes = Vec::new();
        let mut held_copies = Vec::new();
        for j in jobs {
            let p = c.store.scene_payload(j.scene).await?;
            let agents: Vec<u64> = serde_json::from_str(&p.agents_json)
                .map_err(|e| crate::store::corrupt("scenes", "agent_track_ids", j.scene, e))?;
            let scene = |agents: &[u64], combinations, log_replay, job| NewScene {
                dataset_path: j.dataset_path.clone(),
                scene_index: j.scene_index,
                start_frame: j.start_frame,
                window: p.window.clone(),
                agents: agents.iter().map(|a| drfsearch_sim::TrackId(*a)).collect(),
                combinations,
                log_replay,
                validates_job: job,
                holdout: false,
                validates_scene: None,
            };
            let job = Some(j.id.clone());
            validation.push(scene(
                &agents,
                Some(vec![j.combination]),
                false,
                job.clone(),
            ));
            validation.push(scene(&[], None, true, job.clone()));
            parent_scenes.push(scene(&[], None, true, job));
            search_scenes.push(scene(&agents, None, false, None));
        }
        for h in &held {
            let scene = |agents: &[u64], combinations, log_replay, holdout| NewScene {
                dataset_path: h.dataset_path.clone(),
                scene_index: h.scene_index,
                start_frame: h.start_frame,
                window: h.window.clone(),
                agents: agents.iter().map(|a| drfsearch_sim::TrackId(*a)).collect(),
                combinations,
                log_replay,
                validates_job: None,
                holdout,
                validates_scene: Some(h.scene),
            };
            // A held-out window whose search has no pick (a failed scene) has no critical row.
            if let Some(pick) = h.pick {
                validation.push(scene(&h.agents, Some(vec![pick]), false, false));
            }
            validation.push(scene(&[], None, true, false));
            parent_scenes.push(scene(&[], None, true, false));
            held_copies.push(scene(&h.agents, None, false, true));
        }
        search_scenes.extend(held_copies.iter().cloned());
        // The stored settings are explicit in every field, so they resolve to themselves.
        let stored = c.store.batch_settings(searched).await?;
        let settings =
            crate::settings::BatchSettings::resolve(Some(&stored), &c.config).map_err(|v| {
                crate::store::corrupt("batches", "settings_pb", searched, crate::Error::from(v))
            })?;
        // (purpose, policy, scenes, augment, cycle settings carried on)
        let mut plan = vec![
            (
                BatchPurpose::Validation,
                &child,
                validation.clone(),
                false,
                None,
            ),
            (
                BatchPurpose::Validation,
                &r.parent,
                parent_scenes,
                false,
                None,
            ),
            (
                BatchPurpose::Search,
                &child,
                search_scenes,
                augment_next,
                cycle.clone(),
            ),
        ];
        if let Some(control) = control {
            plan.push((BatchPurpose::Validation, control, validation, false, None));
            if !held_copies.is_empty() {
                plan.push((BatchPurpose::Search, control, held_copies, false, None));
            }
        }
        for (purpose, policy, scenes, augment, cycle) in plan {
            let key = batch_key(round, purpose, policy, searched);
            let b = NewBatch {
                id: BatchId::random(),
                label: format!("round {} {} {}", &round.0[..8], purpose.as_str(), policy),
                policy_version: policy.clone(),
                request_sha256: sha256_hex(key.as_bytes()),
                idempotency_key: Some(key),
                settings: settings.clone(),
                scenes,
                shard_sizing: c.config.shard_sizing(),
                origin: Some(BatchOrigin {
                    round: round.clone(),
                    purpose,
                }),
                augment,
                cycle,
            };
            let inserted = c.store.insert_batch(&b, c.now()).await?;
            tracing::info!(
                round = %round, batch = %inserted.batch_id, purpose = purpose.as_str(),
                policy = %policy, scenes = inserted.scene_ids.len(),
                deduplicated = inserted.deduplicated, "re-validation batch submitted"
            );
            ids.push(inserted.batch_id);
        }
    }
    Ok(ids)
}

/// The idempotency key of one of a round's batches (at most 128 characters).
fn batch_key(
    round: &RoundId,
    purpose: BatchPurpose,
    policy: &PolicyVersion,
    searched: &BatchId,
) -> String {
    let what = format!("{}/{}/{}", purpose.as_str(), policy, searched);
    format!("round-{}-{}", round, &sha256_hex(what.as_bytes())[..32])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(path: Option<&str>, index: u64, start: u64) -> NewScene {
        NewScene {
            dataset_path: path.map(str::to_string),
            scene_index: index,
            start_frame: start,
            window: crate::store::batches::StoredWindow::Bytes(Vec::new()),
            agents: Vec::new(),
            combinations: None,
            log_replay: false,
            validates_job: None,
            holdout: false,
            validates_scene: None,
        }
    }

    fn split(cycle: &pb::CycleSettings, scenes: &[NewScene]) -> Result<Vec<bool>, Violations> {
        let mut v = Violations::default();
        let cfg = Config {
            max_generations: 3,
            ..Config::default()
        };
        let (_, flags) = check_cycle(cycle, &cfg, scenes, |p| Some(p.to_string()), &mut v);
        if v.is_empty() { Ok(flags) } else { Err(v) }
    }

    /// Every window of a scene goes the same way, the share is exact, the seed decides which
    /// scenes, and the order of the batch does not.
    #[test]
    fn the_split_is_by_scene_seeded_and_exact() {
        let scenes: Vec<NewScene> = (0..10)
            .flat_map(|i| {
                [
                    scene(Some("/d/a.zarr"), i, 10),
                    scene(Some("/d/a.zarr"), i, 50),
                ]
            })
            .collect();
        let cycle = pb::CycleSettings {
            validation_fraction: 0.3,
            validation_seed: 7,
            ..Default::default()
        };
        let flags = split(&cycle, &scenes).expect("valid");
        for w in flags.chunks(2) {
            assert_eq!(w[0], w[1], "both windows of a scene on one side");
        }
        assert_eq!(flags.iter().filter(|f| **f).count(), 6, "3 of 10 scenes");
        let mut reversed = scenes.clone();
        reversed.reverse();
        let mut back = split(&cycle, &reversed).expect("valid");
        back.reverse();
        assert_eq!(back, flags, "order-independent");
        let other = split(
            &pb::CycleSettings {
                validation_seed: 8,
                ..cycle.clone()
            },
            &scenes,
        )
        .expect("valid");
        assert_ne!(other, flags, "another seed, other scenes");
        // The same dataset in another folder (another machine, another temporary directory)
        // is split the same way.
        let moved: Vec<NewScene> = scenes
            .iter()
            .map(|s| scene(Some("/elsewhere/x/a.zarr"), s.scene_index, s.start_frame))
            .collect();
        assert_eq!(
            split(&cycle, &moved).expect("valid"),
            flags,
            "path-independent"
        );
        // A named validation dataset holds out all its scenes and none of the others.
        let mut mixed = scenes.clone();
        mixed.push(scene(Some("/d/val.zarr"), 0, 10));
        mixed.push(scene(Some("/d/val.zarr"), 3, 10));
        let named = split(
            &pb::CycleSettings {
                validation_datasets: vec!["/d/val.zarr".into()],
                ..Default::default()
            },
            &mixed,
        )
        .expect("valid");
        assert_eq!(named.iter().filter(|f| **f).count(), 2);
        assert!(named[20] && named[21]);
    }

    /// Splits that leave no scenes on one side, and bad fields, are refused naming the field.
    #[test]
    fn bad_cycle_settings_name_their_field() {
        let scenes = vec![
            scene(Some("/d/a.zarr"), 0, 10),
            scene(Some("/d/a.zarr"), 0, 50),
        ];
        let cases = [
            (
                pb::CycleSettings {
                    validation_fraction: 1.0,
                    ..Default::default()
                },
                "cycle.validation_fraction",
                "leaves no training scenes",
            ),
            (
                pb::CycleSettings {
                    validation_fraction: 1.5,
                    ..Default::default()
                },
                "cycle.validation_fraction",
                "must be in [0, 1]",
            ),
            (
                pb::CycleSettings {
                    validation_fraction: f64::NAN,
                    ..Default::default()
                },
                "cycle.validation_fraction",
                "must be in [0, 1]",
            ),
            (
                pb::CycleSettings {
                    generations: Some(0),
                    ..Default::default()
                },
                "cycle.generations",
                "at least 1",
            ),
            (
                pb::CycleSettings {
                    generations: Some(4),
                    ..Default::default()
                },
                "cycle.generations",
                "above this coordinator's limit of 3",
            ),
            (
                pb::CycleSettings {
                    validation_datasets: vec!["/d/other.zarr".into()],
                    ..Default::default()
                },
                "cycle.validation_datasets[0]",
                "no scene of the batch",
            ),
            (
                pb::CycleSettings {
                    fine_tuning: Some(pb::FineTuning {
                        critical_fraction: Some(-0.1),
                        ..Default::default()
                    }),
                    ..Default::default()
                },
                "cycle.fine_tuning.critical_fraction",
                "must be in [0, 1]",
            ),
        ];
        for (cycle, field, says) in cases {
            let v = split(&cycle, &scenes).expect_err(field);
            assert!(
                v.0.iter()
                    .any(|f| f.field == field && f.description.contains(says)),
                "{field}: {v}"
            );
        }
        // One distinct scene: any held-out share takes it all.
        let v = split(
            &pb::CycleSettings {
                validation_fraction: 0.1,
                ..Default::default()
            },
            &scenes,
        )
        .expect_err("no training scene");
        assert!(v.to_string().contains("no training scenes"), "{v}");
        assert_eq!(
            split(&pb::CycleSettings::default(), &scenes).expect("no split"),
            [false, false]
        );
    }
}
