//! `drfsearch submit` and `drfsearch watch`: send a batch of dataset scenes to the coordinator,
//! and follow a batch's progress (an indicatif bar fed by the WatchBatch stream).
//!
//! By default a batch names its scenes by dataset path, and the coordinator reads the dataset.
//! `--inline` is for a coordinator that cannot (another machine, a container without the data):
//! the CLI cuts the windows with the code the coordinator runs for a reference
//! (`drfsearch_proto::convert::inline::inline_dataset_refs`, over `drfsearch_sim::source`) and
//! sends them in the request, so both ways search the same scenarios and give the same results.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use prost::Message;

use crate::cmd::client::{CoordinatorAddr, MAX_MESSAGE_BYTES, runtime, status};
use crate::common::Steps;
use crate::progress::Progress;

/// A list of indices given as `0,2,5-7`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IndexList(pub Vec<u32>);

/// Parses `0,2,5-7` into `[0, 2, 5, 6, 7]`.
pub fn parse_list(s: &str) -> Result<IndexList, String> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let a: u32 = a.trim().parse().map_err(|_| format!("bad number `{a}`"))?;
                let b: u32 = b.trim().parse().map_err(|_| format!("bad number `{b}`"))?;
                if b < a || b - a > 100_000 {
                    return Err(format!("bad range `{part}`"));
                }
                out.extend(a..=b);
            }
            None => out.push(part.parse().map_err(|_| format!("bad number `{part}`"))?),
        }
    }
    if out.is_empty() {
        return Err("empty list".into());
    }
    Ok(IndexList(out))
}

/// What to search: scenes of a dataset and the search settings.
#[derive(Debug, Clone, clap::Args)]
pub struct BatchArgs {
    /// Lyft-format zarr dataset, as the coordinator sees it (default: the real sample); with
    /// `submit --inline`, as this machine sees it.
    #[arg(long, env = "DRFSEARCH_DATA")]
    pub data: Option<PathBuf>,
    /// Scene indices: a list and/or ranges, e.g. `0,2,5-7`.
    #[arg(long, default_value = "0", value_parser = parse_list, env = "DRFSEARCH_SCENES")]
    pub scenes: IndexList,
    /// Start frames of the windows (every scene gets one window per start), e.g. `10,60`.
    #[arg(long, default_value = "10", value_parser = parse_list, env = "DRFSEARCH_START")]
    pub start: IndexList,
    #[command(flatten)]
    pub steps: Steps,
    /// M: agents given a DRF behaviour (2^M combinations per scene).
    #[arg(long, default_value_t = 6, env = "DRFSEARCH_AGENTS")]
    pub agents: u32,
    /// Only vehicles within this distance of the ego at the first step (m).
    #[arg(long, default_value_t = 60.0, env = "DRFSEARCH_RADIUS")]
    pub radius: f64,
    /// Search with fewer agents when a scene has fewer candidates.
    #[arg(long, env = "DRFSEARCH_ALLOW_FEWER")]
    pub allow_fewer: bool,
    /// Policy version to search against (see the coordinator's registered versions).
    #[arg(
        long = "policy",
        default_value = "replay",
        env = "DRFSEARCH_POLICY_VERSION"
    )]
    pub policy_version: String,
    /// Idempotency key: resubmitting with the same key and body returns the same batch.
    #[arg(long = "key", env = "DRFSEARCH_IDEMPOTENCY_KEY")]
    pub idempotency_key: Option<String>,
    /// A label for the batch.
    #[arg(long, default_value = "", env = "DRFSEARCH_LABEL")]
    pub label: String,
    /// Keep the per-frame series (displacement, distance to reference, speed difference, ego
    /// risk) of only the K most critical combinations of each scene in the results database
    /// (1: the critical pick only); cost terms and verdicts stay for every combination.
    /// Unset: every combination keeps its series.
    #[arg(long, value_name = "K", env = "DRFSEARCH_KEEP_SERIES",
          value_parser = clap::value_parser!(u32).range(1..))]
    pub keep_series: Option<u32>,
}

impl BatchArgs {
    /// The dataset the batch's references name, as an absolute path: `--data` or the sample
    /// found at run time ([`crate::dataset`]).
    pub fn data_path(&self) -> Result<PathBuf, crate::dataset::NoDefaultDataset> {
        let data = crate::dataset::dataset_or_default(self.data.as_deref())?;
        Ok(std::path::absolute(&data).unwrap_or(data))
    }

    /// The request, on `--data` or the sample found at run time.
    pub fn request(&self) -> Result<pb::SubmitBatchRequest, crate::dataset::NoDefaultDataset> {
        Ok(self.request_on(&self.data_path()?))
    }

    /// The request, its scenes named in the dataset at `data`.
    pub fn request_on(&self, data: &Path) -> pb::SubmitBatchRequest {
        let mut scenes = Vec::new();
        for scene in &self.scenes.0 {
            for start in &self.start.0 {
                scenes.push(pb::SceneInput {
                    source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
                        dataset_path: data.to_string_lossy().into_owned(),
                        scene_index: *scene,
                        start_frame: *start,
                    })),
                    ..Default::default()
                });
            }
        }
        pb::SubmitBatchRequest {
            scenes,
            settings: Some(pb::SearchSettings {
                agents: self.agents,
                radius_m: self.radius,
                allow_fewer: self.allow_fewer,
                steps: self.steps.get(),
                keep_series: self.keep_series,
                ..Default::default()
            }),
            policy_version: self.policy_version.clone(),
            idempotency_key: self.idempotency_key.clone().unwrap_or_default(),
            label: self.label.clone(),
            cycle: None,
        }
    }

    /// Opens the dataset at `data` and checks that the batch's scenes are in it, before
    /// anything is submitted.
    pub fn check_on(&self, data: &Path) -> anyhow::Result<()> {
        let ds = crate::dataset::open("--data", data)?;
        crate::dataset::check_scenes("--scenes", &ds, self.scenes.0.iter().map(|&s| s as usize))
    }
}

/// `drfsearch submit`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    #[command(flatten)]
    pub batch: BatchArgs,
    /// Follow the batch until it ends and print its scenes.
    #[arg(long, env = "DRFSEARCH_WAIT")]
    pub wait: bool,
    /// Read `--data` here and send the scenario windows in the request instead of dataset
    /// references, for a coordinator that cannot read the dataset. Results are the same as by
    /// reference. The whole batch travels in one message of at most 64 MiB (the coordinator's
    /// default `max_message_bytes`; a 40-step window of the sample is 0.23 MiB, so about 280
    /// windows): a larger batch is refused before sending; split it into several batches.
    #[arg(long, env = "DRFSEARCH_INLINE")]
    pub inline: bool,
}

/// Replaces the request's dataset references with the windows cut here (a progress bar while
/// cutting), and checks that the request fits in one message.
pub fn inline_windows(req: &mut pb::SubmitBatchRequest) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let bar = Progress::bar(req.scenes.len() as u64, "windows");
    let cut = drfsearch_proto::convert::inline::inline_dataset_refs(req, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    });
    bar.finish_and_clear();
    cut.context("cutting the windows to send inline")?;
    let bytes = req.encoded_len();
    let mib = |b: usize| b as f64 / (1 << 20) as f64;
    tracing::info!(
        windows = req.scenes.len(),
        bytes,
        seconds = t0.elapsed().as_secs_f64(),
        "cut the inline windows"
    );
    anyhow::ensure!(
        bytes <= MAX_MESSAGE_BYTES,
        "the batch with {} inline windows is {:.1} MiB, above the {:.0} MiB message limit: \
         submit fewer scenes or start frames per batch",
        req.scenes.len(),
        mib(bytes),
        mib(MAX_MESSAGE_BYTES)
    );
    eprintln!(
        "cut {} windows ({:.1} MiB) in {:.2} s",
        req.scenes.len(),
        mib(bytes),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Submits and prints the batch id; returns the response.
pub async fn submit(
    c: &mut SearchServiceClient<Channel>,
    req: pb::SubmitBatchRequest,
) -> anyhow::Result<pb::SubmitBatchResponse> {
    let r = c
        .submit_batch(req)
        .await
        .map_err(|s| status("submitting the batch", s))?
        .into_inner();
    eprintln!(
        "batch {} ({} scenes, {} combinations){}",
        r.batch_id,
        r.scene_ids.len(),
        r.total_combinations,
        if r.deduplicated {
            ", already submitted with this key"
        } else {
            ""
        }
    );
    Ok(r)
}

/// Follows a batch with a progress bar until it ends; returns the last summary.
pub async fn watch(
    c: &mut SearchServiceClient<Channel>,
    batch: &str,
) -> anyhow::Result<pb::BatchSummary> {
    let mut stream = c
        .watch_batch(pb::WatchBatchRequest {
            batch_id: batch.to_string(),
        })
        .await
        .map_err(|s| status("watching the batch", s))?
        .into_inner();
    let mut bar = BatchBar::new();
    while let Some(ev) = stream
        .message()
        .await
        .map_err(|s| status("watching the batch", s))?
    {
        bar.update(&ev);
        if ev.finished {
            break;
        }
    }
    bar.finish()
        .context("the watch stream ended without an event")
}

/// A progress bar following one batch's WatchBatch events: the combinations done, a line per
/// finished scene, and the batch's status when it ends.
pub struct BatchBar {
    bar: Progress,
    last: Option<pb::BatchSummary>,
}

impl Default for BatchBar {
    fn default() -> Self {
        Self::new()
    }
}

impl BatchBar {
    pub fn new() -> BatchBar {
        BatchBar {
            bar: Progress::bar(0, "unrolls"),
            last: None,
        }
    }

    pub fn update(&mut self, ev: &pb::BatchEvent) {
        if let Some(b) = &ev.batch {
            let p = b.progress.unwrap_or_default();
            self.bar.set_length(p.total_combinations);
            self.bar.set_position(p.done_combinations);
            self.bar.set_message(format!(
                "{:?} {}/{} scenes",
                b.status(),
                p.complete_scenes,
                p.total_scenes
            ));
            self.last = Some(b.clone());
        }
        for s in &ev.scenes_finished {
            self.bar.println(format!(
                "scene {} (position {}): {:?}{}",
                s.scene_id,
                s.position,
                s.status(),
                s.critical
                    .as_ref()
                    .map(|c| format!(", critical combination {} (J = {:.2})", c.index, c.cost))
                    .unwrap_or_default()
            ));
        }
    }

    /// Clears the bar and prints the batch's status; its last summary, if any event came.
    pub fn finish(self) -> Option<pb::BatchSummary> {
        self.bar.finish_and_clear();
        let b = self.last?;
        eprintln!(
            "batch {} {:?}{}",
            b.batch_id,
            b.status(),
            if b.error.is_empty() {
                String::new()
            } else {
                format!(": {}", crate::common::printable(&b.error))
            }
        );
        Some(b)
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut req = a.batch.request()?;
        if a.inline {
            // Blocking zarr reads: off the async workers.
            req = tokio::task::spawn_blocking(move || inline_windows(&mut req).map(|()| req))
                .await
                .context("cutting the windows")??;
        }
        let mut c = a.coordinator.connect().await?;
        let r = submit(&mut c, req).await?;
        println!("{}", r.batch_id);
        if a.wait {
            watch(&mut c, &r.batch_id).await?;
            crate::cmd::results::print_batch(&mut c, &r.batch_id, false).await?;
        }
        Ok(())
    })
}

/// `drfsearch watch`.
#[derive(Debug, clap::Args)]
pub struct WatchArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorAddr,
    /// The batch id.
    pub batch: String,
}

pub fn run_watch(a: WatchArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let mut c = a.coordinator.connect().await?;
        let b = watch(&mut c, &a.batch).await?;
        anyhow::ensure!(
            b.status() == pb::BatchStatus::Succeeded,
            "batch {} ended {:?}",
            b.batch_id,
            b.status()
        );
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_and_ranges_parse() {
        assert_eq!(parse_list("0,2,5-7"), Ok(IndexList(vec![0, 2, 5, 6, 7])));
        assert_eq!(parse_list(" 3 "), Ok(IndexList(vec![3])));
        assert!(parse_list("7-5").is_err());
        assert!(parse_list("x").is_err());
        assert!(parse_list("").is_err());
    }

    #[derive(clap::Parser)]
    struct Batch {
        #[command(flatten)]
        batch: BatchArgs,
    }

    fn inline_request(args: &[&str]) -> (pb::SubmitBatchRequest, anyhow::Result<()>) {
        use clap::Parser;
        let data = drfsearch_sim::testdata::require_lyft_sample();
        let data = data.to_string_lossy();
        let mut argv = vec!["batch", "--data", &data];
        argv.extend_from_slice(args);
        let mut req = Batch::try_parse_from(argv)
            .expect("args")
            .batch
            .request()
            .expect("request");
        let r = inline_windows(&mut req);
        (req, r)
    }

    #[test]
    fn inline_batches_fit_in_one_message_or_are_refused_before_sending() {
        let (req, r) = inline_request(&["--start", "10,60"]);
        r.expect("two windows fit");
        assert!(
            req.scenes
                .iter()
                .all(|s| matches!(s.source, Some(pb::scene_input::Source::Inline(_))))
        );
        // 453 windows of 40 steps: about 106 MiB.
        let (_, r) = inline_request(&["--scenes", "0,0,0", "--start", "0-150"]);
        let msg = r.expect_err("over the limit").to_string();
        assert!(msg.contains("453 inline windows"), "{msg}");
        assert!(msg.contains("MiB, above the 64 MiB message limit"), "{msg}");
    }
}
