//! `drfsearch results`: a batch's scenes and critical picks as a table, or one scene's
//! per-combination results; `--json` prints the responses as JSON instead.

use drfsearch_harness::report::{batch_json, batch_table, scene_results_json, scene_results_table};
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;

use crate::cmd::client::{CoordinatorAddr, runtime, status};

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
        let doc = batch_json(&b);
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(b);
    }
    let t = batch_table(&b);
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
        let rows = scene_results_json(&results, critical);
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    let t = scene_results_table(&results, m, critical);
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
