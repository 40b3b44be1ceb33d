//! `drfsearch rounds`, `drfsearch table` and `drfsearch retrain`: the training rounds of a
//! coordinator, the seed paper's Table 2 for a retrained version (GetCycleTable, the
//! `cycle_table` view), and asking for a round now.

use drfsearch_harness::report::{render_table, rounds_json, rounds_table, table_json};
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;

use crate::cmd::client::{CoordinatorAddr, runtime, status};

/// `drfsearch table`.
#[derive(Debug, clap::Args)]
pub struct TableArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// The retrained (child) policy version.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: String,
    /// Print JSON instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// `drfsearch retrain`.
#[derive(Debug, clap::Args)]
pub struct RetrainArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// The policy version whose pending augmentation jobs to retrain on.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: String,
}

/// `drfsearch rounds`.
#[derive(Debug, clap::Args)]
pub struct RoundsArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// Only the rounds retraining this version.
    #[arg(long, env = "DRFSEARCH_POLICY")]
    pub policy: Option<String>,
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// Table 2 of `child`.
pub async fn cycle_table(
    c: &mut SearchServiceClient<Channel>,
    child: &str,
) -> anyhow::Result<pb::GetCycleTableResponse> {
    Ok(c.get_cycle_table(pb::GetCycleTableRequest {
        policy_version: child.to_string(),
    })
    .await
    .map_err(|s| status(&format!("reading the cycle table of {child}"), s))?
    .into_inner())
}

pub fn run_table(a: TableArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let t = cycle_table(&mut c, &a.policy).await?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&table_json(&t))?);
        } else {
            print!("{}", render_table(&t));
        }
        Ok(())
    })
}

pub fn run_retrain(a: RetrainArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let r = c
            .request_training_round(pb::RequestTrainingRoundRequest {
                policy_version: a.policy.clone(),
            })
            .await
            .map_err(|s| status(&format!("requesting a round of {}", a.policy), s))?
            .into_inner();
        println!(
            "{} pending augmentation jobs of {} will be the next training round",
            r.pending_jobs, a.policy
        );
        Ok(())
    })
}

pub fn run_rounds(a: RoundsArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let rounds = c
            .list_training_rounds(pb::ListTrainingRoundsRequest {
                parent_version: a.policy.clone().unwrap_or_default(),
            })
            .await
            .map_err(|s| status("listing training rounds", s))?
            .into_inner()
            .rounds;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&rounds_json(&rounds))?);
        } else {
            println!("{}", rounds_table(&rounds));
        }
        Ok(())
    })
}
