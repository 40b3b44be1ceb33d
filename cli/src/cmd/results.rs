//! `drfsearch results`: a batch's scenes and critical picks as a table, or one scene's
//! per-combination results; `--json` prints the responses as JSON instead.

use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use serde_json::json;

use crate::cmd::client::{CoordinatorAddr, runtime, status};
use crate::common::table;

/// `drfsearch results`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// The batch id.
    pub batch: String,
    /// Show every combination of the scene at this position in the batch.
    #[arg(long, env = "DRFSEARCH_RESULTS_SCENE")]
    pub scene: Option<u32>,
    /// Print JSON instead of tables.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

fn hex_bits(index: u64, agents: usize) -> String {
    (0..agents)
        .map(|i| if (index >> i) & 1 == 1 { 'A' } else { 'c' })
        .collect()
}

/// Prints the batch's scenes (status, agents, critical pick).
pub async fn print_batch(
    c: &mut SearchServiceClient<Channel>,
    batch: &str,
    as_json: bool,
) -> anyhow::Result<pb::GetBatchResponse> {
    let b = c
        .get_batch(pb::GetBatchRequest {
            batch_id: batch.to_string(),
        })
        .await
        .map_err(|s| status("reading the batch", s))?
        .into_inner();
    if as_json {
        let scenes: Vec<_> = b
            .scenes
            .iter()
            .map(|s| {
                json!({
                    "scene_id": s.scene_id, "position": s.position,
                    "status": format!("{:?}", s.status()), "scene_index": s.scene_index,
                    "start_frame": s.start_frame, "dataset_path": s.dataset_path,
                    "agents": s.agent_track_ids,
                    "combinations": s.total_combinations, "done": s.done_combinations,
                    "critical": s.critical.as_ref().map(|k| json!({
                        "index": k.index, "cost": k.cost,
                        "distance": k.terms.map(|t| t.distance),
                        "accidents": k.terms.map(|t| t.accidents),
                    })),
                    "error": s.error,
                })
            })
            .collect();
        let summary = b.batch.as_ref().map(|s| {
            json!({"batch_id": s.batch_id, "status": format!("{:?}", s.status()),
                   "policy_version": s.policy_version, "agents": s.agents, "steps": s.steps,
                   "error": s.error})
        });
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"batch": summary, "scenes": scenes}))?
        );
        return Ok(b);
    }
    let mut t = table(&[
        "pos",
        "scene id",
        "scene",
        "start",
        "status",
        "agents",
        "critical",
        "behaviours",
        "J",
        "accidents",
    ]);
    for s in &b.scenes {
        let k = s.critical.as_ref();
        t.add_row(vec![
            s.position.to_string(),
            s.scene_id.clone(),
            s.scene_index.to_string(),
            s.start_frame.to_string(),
            format!("{:?}", s.status()),
            s.agent_track_ids.len().to_string(),
            k.map(|k| k.index.to_string()).unwrap_or_default(),
            k.map(|k| hex_bits(k.index, s.agent_track_ids.len()))
                .unwrap_or_default(),
            k.map(|k| format!("{:.3}", k.cost)).unwrap_or_default(),
            k.and_then(|k| k.terms)
                .map(|t| t.accidents.to_string())
                .unwrap_or_default(),
        ]);
    }
    if let Some(s) = &b.batch {
        println!(
            "batch {} {:?}: policy {}, M = {}, {} steps",
            s.batch_id,
            s.status(),
            s.policy_version,
            s.agents,
            s.steps
        );
    }
    println!("{t}");
    println!("behaviours: agent i (nearest first) A = aggressive, c = cautious");
    Ok(b)
}

async fn print_scene(
    c: &mut SearchServiceClient<Channel>,
    b: &pb::GetBatchResponse,
    position: u32,
    as_json: bool,
) -> anyhow::Result<()> {
    let scene = b
        .scenes
        .iter()
        .find(|s| s.position == position)
        .ok_or_else(|| anyhow::anyhow!("the batch has no scene at position {position}"))?;
    let mut results = Vec::new();
    let mut start = 0;
    loop {
        let r = c
            .get_scene_results(pb::GetSceneResultsRequest {
                scene_id: scene.scene_id.clone(),
                start_index: start,
                limit: 4096,
                omit_series: true,
            })
            .await
            .map_err(|s| status("reading scene results", s))?
            .into_inner();
        results.extend(r.results);
        match r.next_start_index {
            Some(n) => start = n,
            None => break,
        }
    }
    let m = scene.agent_track_ids.len();
    let critical = scene.critical.as_ref().map(|k| k.index);
    if as_json {
        let rows: Vec<_> = results
            .iter()
            .map(|r| {
                let mt = r.metrics.as_ref();
                json!({"index": r.index, "cost": r.cost,
                       "distance": r.terms.map(|t| t.distance),
                       "accidents": r.terms.map(|t| t.accidents),
                       "collisions": mt.map(|m| m.collisions.len()),
                       "intervention": mt.and_then(|m| m.intervention).map(|f| json!({
                           "validator": format!("{:?}", f.validator()), "frame": f.frame})),
                       "critical": Some(r.index) == critical})
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    let mut t = table(&[
        "index",
        "behaviours",
        "J",
        "distance",
        "accidents",
        "intervention",
        "",
    ]);
    for r in &results {
        let mt = r.metrics.as_ref();
        t.add_row(vec![
            r.index.to_string(),
            hex_bits(r.index, m),
            format!("{:.3}", r.cost),
            r.terms
                .map(|t| format!("{:.1}", t.distance))
                .unwrap_or_default(),
            r.terms.map(|t| t.accidents.to_string()).unwrap_or_default(),
            mt.and_then(|m| m.intervention)
                .map(|f| format!("{:?} @ {}", f.validator(), f.frame))
                .unwrap_or_default(),
            if Some(r.index) == critical {
                "critical".into()
            } else {
                String::new()
            },
        ]);
    }
    println!(
        "scene {} (position {position}): agents {:?}",
        scene.scene_id, scene.agent_track_ids
    );
    println!("{t}");
    Ok(())
}

pub fn run(a: Args) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let quiet = a.json && a.scene.is_some();
        let b = if quiet {
            c.get_batch(pb::GetBatchRequest {
                batch_id: a.batch.clone(),
            })
            .await
            .map_err(|s| status("reading the batch", s))?
            .into_inner()
        } else {
            print_batch(&mut c, &a.batch, a.json).await?
        };
        if let Some(pos) = a.scene {
            print_scene(&mut c, &b, pos, a.json).await?;
        }
        Ok(())
    })
}
