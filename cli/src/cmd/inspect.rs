//! `drfsearch inspect`: what is in a dataset.

use std::path::PathBuf;

use drfsearch_sim::zarr::inventory::Inventory;

use crate::common::table;
use crate::progress::Progress;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Lyft-format zarr dataset (default: the real sample beside the checkout, else the
    /// synthetic default).
    #[arg(env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// How many scenes to list and scan for agent classes (0 = all).
    #[arg(long, default_value_t = 10, env = "DRFSEARCH_INSPECT_SCENES")]
    pub scenes: usize,
    /// Print JSON instead of tables.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let data = crate::common::dataset(args.data.as_deref(), None)?;
    let path = data.path();
    let ds = drfsearch_sim::dataset::open("dataset", path)?;
    let n = if args.scenes == 0 {
        ds.num_scenes()
    } else {
        args.scenes.min(ds.num_scenes())
    };
    let pb = Progress::bar(n as u64, "scanning");
    let report = Inventory::scan(&ds, path.display().to_string(), n, &mut || pb.inc(1))?;
    pb.finish_and_clear();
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
