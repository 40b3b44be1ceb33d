//! `drfsearch augment` and `drfsearch behaviours`: critical picks replayed with the
//! DRF-controlled ego and written as Lyft-format demonstrations, and the desired behaviours
//! that ego can show.

use std::time::Instant;

use anyhow::Context;
use drfsearch_sim::augment::{AugmentSummary, DrfEgo, demonstrate_all_with, write_demonstrations};
use drfsearch_sim::metrics::Validator;
use serde_json::json;

use crate::common::table;
use crate::progress::Progress;

use drfsearch_sim::flags::behaviour_set;
pub use drfsearch_sim::flags::{AugmentArgs as Args, BehavioursArgs};

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(out) = &args.out {
        anyhow::ensure!(
            args.overwrite || !out.exists(),
            "{} exists (pass --overwrite to replace it)",
            out.display()
        );
    }
    let behaviour = args.behaviour()?;
    let ego = DrfEgo::new(behaviour.clone())
        .with_context(|| format!("behaviour `{}`", behaviour.name))?;
    let picks = args.picks()?;
    let path = drfsearch_sim::dataset::dataset_or_default(args.data.as_deref())?;
    let dataset = drfsearch_sim::dataset::open("--data", &path)?;
    let cfg = args.config();
    let started = Instant::now();
    let sp = Progress::bar(picks.len() as u64, "demonstrations");
    let demos = demonstrate_all_with(&dataset, &picks, &ego, &cfg, &|| sp.inc(1))?;
    let summary = AugmentSummary::of(&demos);
    let written = match &args.out {
        Some(out) if summary.accepted > 0 => Some(write_demonstrations(
            out,
            &dataset,
            &demos,
            &behaviour,
            &cfg,
            args.overwrite,
        )?),
        _ => None,
    };
    sp.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    if args.json {
        let rejected: Vec<_> = demos
            .iter()
            .filter_map(|d| {
                d.rejection.map(|r| {
                    json!({"scene": d.pick.scene, "start_frame": d.pick.start_frame,
                           "combination": d.pick.combination, "reason": r.as_str()})
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "out": written.as_ref().and(args.out.as_ref()).map(|p| p.display().to_string()),
                "behaviour": behaviour.name,
                "summary": summary,
                "rejected": rejected,
                // Per pick, the DRF ego's own failures in the columns of Table 2: the floor a
                // policy evaluated on the same picks is compared with.
                "flags": demos.iter().map(|d| json!({
                    "scene": d.pick.scene,
                    "start_frame": d.pick.start_frame,
                    "at_fault": d.metrics.at_fault(),
                    "collision_front": d.metrics.fails(Validator::CollisionFront),
                    "collision_rear": d.metrics.fails(Validator::CollisionRear),
                    "collision_side": d.metrics.fails(Validator::CollisionSide),
                    "off_road": d.metrics.fails(Validator::DistanceToReference),
                })).collect::<Vec<_>>(),
                "seconds": secs,
            }))?
        );
    } else {
        let mut t = table(&[
            "picks",
            "accepted",
            "rejected",
            "behaviour",
            "rule active (demos / steps)",
            "aggressive driving",
            "seconds",
        ]);
        let reasons: Vec<String> = summary
            .rejected
            .iter()
            .map(|(r, n)| format!("{r}: {n}"))
            .collect();
        t.add_row(vec![
            summary.picks.to_string(),
            summary.accepted.to_string(),
            if reasons.is_empty() {
                "0".into()
            } else {
                reasons.join(", ")
            },
            behaviour.name.clone(),
            format!(
                "{} / {} of {}",
                summary.followed_demonstrations, summary.followed_steps, summary.steps
            ),
            summary.aggressive_driving.to_string(),
            format!("{secs:.2}"),
        ]);
        println!("{t}");
        for d in demos.iter().filter(|d| d.rejection.is_some()).take(20) {
            if let Some(r) = d.rejection {
                println!(
                    "rejected: scene {} frame {} combination {}: {r}",
                    d.pick.scene, d.pick.start_frame, d.pick.combination
                );
            }
        }
    }
    match (written, &args.out) {
        (Some(p), Some(out)) => eprintln!(
            "wrote {} demonstrations to {} ({} rejected, not written)",
            p.scenes.len(),
            out.display(),
            summary.picks - summary.accepted
        ),
        (_, None) => eprintln!(
            "checked {} picks: {} accepted, {} rejected (nothing written: --check-only)",
            summary.picks,
            summary.accepted,
            summary.picks - summary.accepted
        ),
        (None, Some(out)) => anyhow::bail!(
            "no demonstration was accepted ({} picks rejected): nothing written to {}",
            summary.picks,
            out.display()
        ),
    }
    Ok(())
}

pub fn run_behaviours(args: BehavioursArgs) -> anyhow::Result<()> {
    let set = behaviour_set(args.behaviours.as_ref())?;
    if args.toml {
        print!("{}", set.to_toml_string()?);
        return Ok(());
    }
    let mut t = table(&["behaviour", "when followed", "ego DRF"]);
    for (name, b) in set.iter() {
        let rule = b.when_followed.as_ref().map_or("-".to_string(), |r| {
            format!(
                "gap < {} m, |lateral| <= {} m: toward {} m/s, gain {}/step, <= {} m/s^2",
                r.gap, r.corridor_half_width, r.target_speed, r.gain, r.max_accel
            )
        });
        let drf = format!(
            "SD {} m, C_t {}, p {}/{}",
            b.drf.safe_distance, b.drf.risk_threshold, b.drf.p_keep, b.drf.p_brake
        );
        t.add_row(vec![name.to_string(), rule, drf]);
    }
    println!("{t}");
    for (name, b) in set.iter() {
        println!("{name}: {}", b.description);
    }
    println!("every parameter in full: drfsearch behaviours --toml");
    Ok(())
}
