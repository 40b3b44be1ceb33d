//! `drfsearch synth`: a seeded synthetic dataset in the Lyft format.

use std::path::PathBuf;

use anyhow::Context;
use drfsearch_sim::synth::{SynthConfig, generate};
use drfsearch_sim::zarr::{Compression, WriteOptions, write_dataset};

use crate::progress::Progress;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Number of scenes.
    #[arg(long, default_value_t = 16, env = "DRFSEARCH_SYNTH_SCENES")]
    pub scenes: usize,
    /// Master seed: the same seed gives the same dataset, byte for byte.
    #[arg(long, default_value_t = 0, env = "DRFSEARCH_SYNTH_SEED")]
    pub seed: u64,
    /// Frames per scene (10 Hz).
    #[arg(long, default_value_t = 248, env = "DRFSEARCH_SYNTH_FRAMES")]
    pub frames: usize,
    /// Output folder (a zarr group).
    #[arg(long, env = "DRFSEARCH_SYNTH_OUT")]
    pub out: PathBuf,
    /// Chunk compression: `blosc` (LZ4 + shuffle, like the Lyft files) or `raw`.
    #[arg(long, default_value = "blosc", value_parser = ["blosc", "raw"], env = "DRFSEARCH_COMPRESSION")]
    pub compression: String,
    /// Replace an existing dataset at `--out`.
    #[arg(long, env = "DRFSEARCH_OVERWRITE")]
    pub overwrite: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let contents = synthesise(&args)?;
    println!(
        "wrote {} scenes, {} frames, {} agents to {}",
        contents.scenes.len(),
        contents.frames.len(),
        contents.agents.len(),
        args.out.display()
    );
    Ok(())
}

/// Generates and writes the dataset; returns what was written.
pub fn synthesise(args: &Args) -> anyhow::Result<drfsearch_sim::zarr::DatasetContents> {
    let cfg = SynthConfig {
        num_scenes: args.scenes,
        seed: args.seed,
        frames_per_scene: args.frames,
        ..Default::default()
    };
    let pb = Progress::spinner(&format!("generating {} scenes", args.scenes));
    let contents = generate(&cfg)?;
    pb.set_message(format!("writing {}", args.out.display()));
    let compression = if args.compression == "raw" {
        Compression::Raw
    } else {
        Compression::BloscLz4 { shuffle: true }
    };
    let opts = WriteOptions {
        compression,
        overwrite: args.overwrite,
        ..Default::default()
    };
    write_dataset(&args.out, &contents, &opts)
        .with_context(|| format!("writing {}", args.out.display()))?;
    pb.finish_and_clear();
    Ok(contents)
}
