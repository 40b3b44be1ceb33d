//! `drfsearch submit` and `drfsearch watch`: send a batch of dataset scenes to the coordinator,
//! and follow a batch's progress (an indicatif bar fed by the WatchBatch stream).
//!
//! By default a batch names its scenes by dataset path, and the coordinator reads the dataset.
//! `--inline` is for a coordinator that cannot (another machine, a container without the data):
//! the CLI cuts the windows with the code the coordinator runs for a reference
//! (`drfsearch_proto::convert::inline::inline_dataset_refs`, over `drfsearch_sim::source`) and
//! sends them in the request, so both ways search the same scenarios and give the same results.

use std::time::Instant;

use anyhow::Context;
use drfsearch_proto::client::Channel;
use drfsearch_proto::v1 as pb;
use drfsearch_proto::v1::search_service_client::SearchServiceClient;
use prost::Message;

use crate::cmd::client::{CoordinatorAddr, MAX_MESSAGE_BYTES, runtime, status};
use crate::progress::{BatchBar, Progress};

pub use drfsearch_sim::flags::{IndexList, parse_list};

pub use drfsearch_proto::flags::BatchArgs;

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
