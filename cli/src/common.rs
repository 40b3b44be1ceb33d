//! Arguments and helpers shared by several subcommands: choosing a dataset and a scenario,
//! tables.

pub use drfsearch_harness::report::table;
pub use drfsearch_sim::flags::{ScenarioArgs, Steps};

pub use drfsearch_worker::policy::options::EgoArgs;

/// `s` with control characters replaced by spaces: text from the coordinator (a worker's
/// failure reason) printed to a terminal must not carry escape sequences that move the cursor,
/// rewrite earlier lines or change the terminal's title.
pub fn printable(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect()
}
