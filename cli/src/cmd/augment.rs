//! `drfsearch augment` and `drfsearch behaviours`: critical picks replayed with the
//! DRF-controlled ego and written as Lyft-format demonstrations, and the desired behaviours
//! that ego can show.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use drfsearch_sim::augment::{
    AugmentConfig, AugmentSummary, BehaviourSet, CriticalPick, DrfEgo, demonstrate_all_with,
    write_demonstrations,
};
use drfsearch_sim::ids::TrackId;
use drfsearch_sim::metrics::Validator;
use drfsearch_sim::search::SelectionConfig;
use serde_json::json;

use crate::common::{Steps, table};
use crate::progress::Progress;

/// `drfsearch augment`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The dataset the picks come from (default: the real sample beside the checkout).
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// Critical picks as JSON: a list of picks, `{"picks": [...]}` or `drfsearch results
    /// --json` output. Without it, one pick from --scene/--start/--agents/--combination.
    #[arg(long, env = "DRFSEARCH_PICKS", conflicts_with_all = ["combination", "track"])]
    pub picks: Option<PathBuf>,
    /// One pick: scene index.
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_SCENE")]
    pub scene: usize,
    /// One pick: scene-local start frame.
    #[arg(long, default_value_t = 10, env = "DRFSEARCH_START")]
    pub start: usize,
    #[command(flatten)]
    pub steps: Steps,
    /// One pick: M, the DRF agents (selected as the search does: nearest moving vehicles
    /// within --radius).
    #[arg(long, default_value_t = 6, env = "DRFSEARCH_AGENTS")]
    pub agents: usize,
    /// One pick: the DRF agents' track ids, nearest first, instead of selecting M.
    #[arg(long = "track", value_delimiter = ',', env = "DRFSEARCH_TRACKS")]
    pub track: Vec<u64>,
    /// One pick: the combination index (bit i set = agent i aggressive).
    #[arg(long, env = "DRFSEARCH_COMBINATION")]
    pub combination: Option<u64>,
    /// The desired behaviour of the ego (see `drfsearch behaviours`).
    #[arg(
        long,
        default_value = "assertive-when-followed",
        env = "DRFSEARCH_BEHAVIOUR"
    )]
    pub behaviour: String,
    /// A TOML file of extra or overriding behaviours.
    #[arg(long, env = "DRFSEARCH_BEHAVIOURS")]
    pub behaviours: Option<PathBuf>,
    /// Logged frames written before each window (the start frame needs this many).
    #[arg(long, default_value_t = 10, env = "DRFSEARCH_HISTORY")]
    pub history: usize,
    /// Agent selection for picks that give M: vehicles within this distance (m).
    #[arg(long, default_value_t = 60.0, env = "DRFSEARCH_RADIUS")]
    pub radius: f64,
    /// Agent selection: skip vehicles whose logged speed stays below this (m/s).
    #[arg(long, default_value_t = 1.0, env = "DRFSEARCH_MIN_SPEED")]
    pub min_speed: f64,
    /// Keep only demonstrations in which the behaviour's follower rule applied (the others are
    /// rejected as `rule_inactive`).
    #[arg(long, env = "DRFSEARCH_REQUIRE_RULE")]
    pub require_rule: bool,
    /// Output zarr (written to a temporary folder beside it, then renamed).
    #[arg(
        long,
        env = "DRFSEARCH_AUGMENT_OUT",
        required_unless_present = "check_only"
    )]
    pub out: Option<PathBuf>,
    /// Replay and check every pick and report, writing nothing: how often the DRF ego itself
    /// fails in these critical scenarios (the floor a policy is compared with).
    #[arg(long, env = "DRFSEARCH_CHECK_ONLY", conflicts_with_all = ["out", "overwrite"])]
    pub check_only: bool,
    /// Replace an existing output.
    #[arg(long, env = "DRFSEARCH_OVERWRITE")]
    pub overwrite: bool,
    /// Print JSON instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// `drfsearch behaviours`.
#[derive(Debug, clap::Args)]
pub struct BehavioursArgs {
    /// A TOML file of extra or overriding behaviours to list with the built-in ones.
    #[arg(long, env = "DRFSEARCH_BEHAVIOURS")]
    pub behaviours: Option<PathBuf>,
    /// Print every behaviour in full as TOML (a starting point for a behaviour file).
    #[arg(long, env = "DRFSEARCH_TOML")]
    pub toml: bool,
}

pub fn behaviour_set(file: Option<&PathBuf>) -> anyhow::Result<BehaviourSet> {
    let mut set = BehaviourSet::builtin();
    if let Some(f) = file {
        set.load(f)?;
    }
    Ok(set)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(out) = &args.out {
        anyhow::ensure!(
            args.overwrite || !out.exists(),
            "{} exists (pass --overwrite to replace it)",
            out.display()
        );
    }
    let set = behaviour_set(args.behaviours.as_ref())?;
    let behaviour = set.get(&args.behaviour)?;
    let ego = DrfEgo::new(behaviour.clone())
        .with_context(|| format!("behaviour `{}`", behaviour.name))?;
    let picks = match &args.picks {
        Some(p) => CriticalPick::load(p)?,
        None => {
            let combination = args.combination.context(
                "give --picks FILE, or one pick with --scene, --start, --agents (or --track) \
                 and --combination",
            )?;
            vec![CriticalPick {
                scene: args.scene,
                start_frame: args.start,
                steps: args.steps.count(),
                agents: args.track.iter().copied().map(TrackId).collect(),
                m: args.track.is_empty().then_some(args.agents),
                combination,
            }]
        }
    };
    anyhow::ensure!(!picks.is_empty(), "no critical picks to replay");
    let path = crate::dataset::dataset_or_default(args.data.as_deref())?;
    let dataset = crate::dataset::open("--data", &path)?;
    let cfg = AugmentConfig {
        history: args.history,
        require_rule: args.require_rule,
        selection: SelectionConfig {
            radius: args.radius,
            min_logged_speed: args.min_speed,
            ..SelectionConfig::default()
        },
        ..AugmentConfig::default()
    };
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
