//! `drfsearch inspect`: what is in a dataset.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use drfsearch_sim::augment::Provenance;
use serde::Serialize;

use crate::common::table;
use crate::progress::Progress;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Lyft-format zarr dataset (default: the real sample beside the checkout).
    #[arg(env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// How many scenes to list and scan for agent classes (0 = all).
    #[arg(long, default_value_t = 10, env = "DRFSEARCH_INSPECT_SCENES")]
    pub scenes: usize,
    /// Print JSON instead of tables.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct SceneSummary {
    index: usize,
    host: String,
    frames: usize,
    agents: usize,
    tracks: usize,
    duration_s: f64,
    ego_speed_min: f64,
    ego_speed_max: f64,
}

#[derive(Debug, Serialize)]
struct Report {
    path: String,
    scenes: usize,
    frames: usize,
    agents: usize,
    traffic_light_faces: usize,
    scanned: Vec<SceneSummary>,
    /// Agent observations per class (argmax label) over the scanned scenes.
    classes: BTreeMap<String, usize>,
    /// Where an augmented dataset's demonstrations come from (`drfsearch augment`).
    #[serde(skip_serializing_if = "Option::is_none")]
    augmentation: Option<Provenance>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let path = crate::dataset::dataset_or_default(args.data.as_deref())?;
    let ds = crate::dataset::open("dataset", &path)?;
    let n = if args.scenes == 0 {
        ds.num_scenes()
    } else {
        args.scenes.min(ds.num_scenes())
    };
    let pb = Progress::bar(n as u64, "scanning");
    let mut scanned = Vec::with_capacity(n);
    let mut classes = BTreeMap::new();
    for i in 0..n {
        let scene = ds
            .load_scene(i)
            .with_context(|| format!("loading scene {i}"))?;
        let agents: usize = scene.frames.iter().map(|f| f.agents.len()).sum();
        for a in scene.frames.iter().flat_map(|f| &f.agents) {
            *classes.entry(a.class.as_str().to_string()).or_insert(0) += 1;
        }
        let speeds = scene.frames.iter().map(|f| f.ego_speed);
        let duration_s = match (scene.frames.first(), scene.frames.last()) {
            (Some(a), Some(b)) => (b.timestamp_ns - a.timestamp_ns) as f64 * 1e-9,
            _ => 0.0,
        };
        scanned.push(SceneSummary {
            index: i,
            host: scene.host.clone(),
            frames: scene.frames.len(),
            agents,
            tracks: scene.num_tracks(),
            duration_s,
            ego_speed_min: speeds.clone().fold(f64::INFINITY, f64::min),
            ego_speed_max: speeds.fold(0.0, f64::max),
        });
        pb.inc(1);
    }
    pb.finish_and_clear();
    let report = Report {
        path: path.display().to_string(),
        scenes: ds.num_scenes(),
        frames: ds.num_frames(),
        agents: ds.num_agents(),
        traffic_light_faces: ds.num_traffic_light_faces(),
        scanned,
        classes,
        augmentation: Provenance::read(&ds)?,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("{}", report.path);
    let mut t = table(&["array", "records"]);
    t.add_row(vec!["scenes".to_string(), report.scenes.to_string()]);
    t.add_row(vec!["frames".to_string(), report.frames.to_string()]);
    t.add_row(vec!["agents".to_string(), report.agents.to_string()]);
    t.add_row(vec![
        "traffic_light_faces".to_string(),
        report.traffic_light_faces.to_string(),
    ]);
    println!("{t}");
    let mut t = table(&[
        "scene",
        "host",
        "frames",
        "agents",
        "tracks",
        "duration s",
        "ego speed m/s",
    ]);
    for s in &report.scanned {
        t.add_row(vec![
            s.index.to_string(),
            s.host.clone(),
            s.frames.to_string(),
            s.agents.to_string(),
            s.tracks.to_string(),
            format!("{:.1}", s.duration_s),
            format!("{:.1}-{:.1}", s.ego_speed_min, s.ego_speed_max),
        ]);
    }
    println!("{t}");
    let mut t = table(&["class", "observations"]);
    for (c, n) in &report.classes {
        t.add_row(vec![c.clone(), n.to_string()]);
    }
    println!("{t}");
    if let Some(p) = &report.augmentation {
        println!(
            "augmented demonstrations (drfsearch {}): behaviour `{}`, from {}; {} scenes written, \
             rejected {:?}",
            p.project_version,
            p.behaviour.name,
            p.source_dataset,
            p.scenes.len(),
            p.rejected
        );
        for sp in p.scenes.iter().take(n) {
            println!(
                "  scene {}: source scene {} frame {} ({} steps, {} history), combination {} of agents {:?}",
                sp.scene,
                sp.source_scene,
                sp.start_frame,
                sp.steps,
                sp.history,
                sp.combination,
                sp.agents.iter().map(|a| a.0).collect::<Vec<_>>()
            );
        }
    }
    Ok(())
}
