//! `drfsearch policies` and `drfsearch publish`: the operator's side of the coordinator's policy
//! registry. `policies` lists the registered versions (ListPolicies) as a table or JSON;
//! `publish` registers a checkpoint folder written by `drfsearch train` (PublishPolicy) so
//! batches can be searched against it. Verifying the checkpoint, its version name and the
//! publish client are `drfsearch_worker::policy::publish` (a trainer process publishes the same
//! way); this module parses flags, calls it and prints.

use std::path::PathBuf;

use anyhow::Context;
use drfsearch_proto::v1 as pb;
use drfsearch_worker::policy::checkpoint::Manifest;
use drfsearch_worker::policy::publish::{Published, list_policies, publish, read_checkpoint};
use drfsearch_worker::policy::{ModelConfig, Preset};
use drfsearch_worker::service::policy_cache::{KIND_CONSTANT_SPEED, KIND_SCRIPTED};
use serde_json::json;

use crate::cmd::client::{CoordinatorAddr, runtime};
use crate::common::table;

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

/// The preset `m` was built from, when it is one (feature settings aside).
fn preset_name(m: &ModelConfig) -> Option<&'static str> {
    [
        (Preset::Small, "small"),
        (Preset::UrbanDriver, "urban-driver"),
    ]
    .into_iter()
    .find(|(p, _)| {
        let p = ModelConfig::preset(*p, m.head);
        (p.d_model, p.subgraph_layers, p.heads, p.mlp_hidden)
            == (m.d_model, m.subgraph_layers, m.heads, m.mlp_hidden)
    })
    .map(|(_, name)| name)
}

/// A short description of a registered manifest: `scripted replay`, `constant-speed`,
/// `il small/spline it 400`, or `unknown` when it is none of those.
fn describe(manifest_json: &str) -> String {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(manifest_json) else {
        return "unknown".into();
    };
    match v.get("kind").and_then(|k| k.as_str()) {
        Some(KIND_SCRIPTED) => format!(
            "scripted {}",
            v.get("ego").and_then(|e| e.as_str()).unwrap_or("?")
        ),
        Some(KIND_CONSTANT_SPEED) => KIND_CONSTANT_SPEED.into(),
        Some(other) => format!("unknown kind `{other}`"),
        None => match serde_json::from_value::<Manifest>(v) {
            Ok(m) => format!(
                "il {}/{} it {}",
                preset_name(&m.model)
                    .map(str::to_string)
                    .unwrap_or_else(|| format!("d{}", m.model.d_model)),
                m.model.head.as_str(),
                m.iteration
            ),
            Err(_) => "unknown".into(),
        },
    }
}

/// `bytes` with a binary unit.
fn size(bytes: u64) -> String {
    match bytes {
        b if b >= 1 << 20 => format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64),
        b if b >= 1 << 10 => format!("{:.1} KiB", b as f64 / (1u64 << 10) as f64),
        b => format!("{b} B"),
    }
}

/// Milliseconds since the Unix epoch as `YYYY-MM-DD HH:MM:SS` UTC (proleptic Gregorian; the
/// days-to-date step is Howard Hinnant's `civil_from_days`).
fn utc(ms: i64) -> String {
    let secs = ms.div_euclid(1000);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

fn print_table(policies: &[pb::PolicyInfo]) {
    let mut t = table(&[
        "version",
        "parent",
        "kind",
        "sha256",
        "size",
        "created (UTC)",
    ]);
    for p in policies {
        t.add_row(vec![
            p.version.clone(),
            p.parent_version.clone(),
            describe(&p.manifest_json),
            p.weights_sha256.chars().take(12).collect(),
            size(p.weights_bytes),
            utc(p.created_unix_ms),
        ]);
    }
    println!("{t}");
}

fn print_json(policies: &[pb::PolicyInfo]) -> anyhow::Result<()> {
    let rows: Vec<_> = policies
        .iter()
        .map(|p| {
            json!({
                "version": p.version,
                "parent": (!p.parent_version.is_empty()).then_some(&p.parent_version),
                "kind": describe(&p.manifest_json),
                "weights_sha256": p.weights_sha256,
                "weights_bytes": p.weights_bytes,
                "created_unix_ms": p.created_unix_ms,
                "manifest": serde_json::from_str::<serde_json::Value>(&p.manifest_json)
                    .unwrap_or(serde_json::Value::String(p.manifest_json.clone())),
            })
        })
        .collect();
    println!("{}", serde_json::to_string_pretty(&rows)?);
    Ok(())
}

pub fn run_list(a: ListArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let policies = list_policies(&mut c).await?;
        if a.json {
            print_json(&policies)
        } else {
            print_table(&policies);
            Ok(())
        }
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

#[cfg(test)]
mod tests {
    use drfsearch_worker::policy::HeadKind;

    use super::*;

    #[test]
    fn utc_formats_known_instants() {
        assert_eq!(utc(0), "1970-01-01 00:00:00");
        // 2024-02-29 12:34:56.789 UTC = 1 709 210 096 789 ms (a leap day).
        assert_eq!(utc(1_709_210_096_789), "2024-02-29 12:34:56");
        // One millisecond before the epoch.
        assert_eq!(utc(-1), "1969-12-31 23:59:59");
    }

    #[test]
    fn manifests_are_described_by_kind() {
        assert_eq!(
            describe(r#"{"kind":"scripted","ego":"replay"}"#),
            "scripted replay"
        );
        assert_eq!(describe(r#"{"kind":"constant-speed"}"#), "constant-speed");
        assert_eq!(describe("not json"), "unknown");
        let m = ModelConfig::preset(Preset::UrbanDriver, HeadKind::Waypoints);
        assert_eq!(preset_name(&m), Some("urban-driver"));
    }
}
