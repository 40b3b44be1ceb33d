//! `drfsearch policies` and `drfsearch publish`: the operator's side of the coordinator's policy
//! registry. `policies` lists the registered versions (ListPolicies) as a table or JSON;
//! `publish` registers a checkpoint folder written by `drfsearch train` (PublishPolicy) so
//! batches can be searched against it. Verifying the checkpoint, its version name and the
//! publish client are `drfsearch_worker::policy::publish` (a trainer process publishes the same
//! way); this module parses flags, calls it and prints.

use std::path::PathBuf;

use anyhow::Context;
use drfsearch_harness::report::{describe, policies_json, policies_table, size};
use drfsearch_worker::policy::publish::{Published, list_policies, publish, read_checkpoint};

use crate::cmd::client::{CoordinatorAddr, runtime};

/// `drfsearch policies`.
#[derive(Debug, clap::Args)]
pub struct ListArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// Print JSON (every field, the manifests parsed) instead of a table.
    #[arg(long, env = "DRFSEARCH_JSON")]
    pub json: bool,
}

/// `drfsearch publish`.
#[derive(Debug, clap::Args)]
pub struct PublishArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// Checkpoint folder written by `drfsearch train` (`manifest.json` and
    /// `weights.safetensors`); published as version `il-<manifest version>`.
    #[arg(long, env = "DRFSEARCH_PUBLISH_CHECKPOINT")]
    pub checkpoint: PathBuf,
    /// Registered version this one was trained from. Default: `il-<manifest parent>` when the
    /// manifest names a parent and the coordinator has it, otherwise none.
    #[arg(long, env = "DRFSEARCH_PUBLISH_PARENT")]
    pub parent: Option<String>,
}

pub fn run_list(a: ListArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let policies = list_policies(&mut c).await?;
        if a.json {
            println!(
                "{}",
                serde_json::to_string_pretty(&policies_json(&policies))?
            );
        } else {
            println!("{}", policies_table(&policies));
        }
        Ok(())
    })
}

pub fn run_publish(a: PublishArgs) -> anyhow::Result<()> {
    // Verified before connecting: a broken folder is reported without a coordinator.
    let ck = read_checkpoint(&a.checkpoint)?;
    runtime()?.block_on(async move {
        let mut search = a.coordinator.connect().await?;
        let mut work = a.coordinator.connect_work().await?;
        let outcome = publish(&mut search, &mut work, &ck, a.parent.as_deref())
            .await
            .with_context(|| format!("publishing {}", a.checkpoint.display()))?;
        match outcome {
            Published::Registered { version, parent } => println!(
                "published {version} ({}, {}{}); search it with `drfsearch submit --policy {version}`",
                describe(&ck.package.manifest_json),
                size(ck.package.weights.len() as u64),
                parent.map(|p| format!(", parent {p}")).unwrap_or_default()
            ),
            Published::AlreadyRegistered { version } => {
                println!("{version} is already registered with these weights")
            }
        }
        Ok(())
    })
}
