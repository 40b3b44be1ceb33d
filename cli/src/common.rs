//! Arguments and helpers shared by several subcommands: choosing a dataset and a scenario,
//! tables.

use std::path::Path;

pub use drfsearch_harness::report::table;
pub use drfsearch_sim::dataset::Chosen;
pub use drfsearch_sim::flags::{ScenarioArgs, Steps};

pub use drfsearch_worker::policy::options::EgoArgs;

/// The dataset a command reads: `--data`, the sample, or the synthetic default (announced in
/// one line), written to `synthetic_at` or to a temporary folder that goes with the value.
pub fn dataset(data: Option<&Path>, synthetic_at: Option<&Path>) -> anyhow::Result<Chosen> {
    let chosen = drfsearch_sim::dataset::named_sample_or_synthetic(data, synthetic_at)?;
    if let Some(line) = chosen.notice() {
        eprintln!("{line}");
    }
    Ok(chosen)
}

/// `s` with control characters replaced by spaces: text from the coordinator (a worker's
/// failure reason) printed to a terminal must not carry escape sequences that move the cursor,
/// rewrite earlier lines or change the terminal's title.
pub fn printable(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect()
}
