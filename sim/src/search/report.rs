//! The per-window report of a many-window search (`drfsearch critical --report`, and its
//! `--json` output): each window's status, agents and critical combination with its cost
//! terms, failures and how many of its combinations had an accident, plus the run's totals.
//! Its JSON form is what dashboards and scripts read, so its field names are a contract.

use serde::Serialize;

use super::windows::{WindowOutcome, WindowResult};
use crate::metrics::Validator;

/// One window of the report.
#[derive(Debug, Serialize)]
pub struct ReportRow {
    pub scene: usize,
    pub start_frame: usize,
    pub steps: usize,
    /// `searched` or `skipped`.
    pub status: &'static str,
    /// Candidate agents found, for skipped windows.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub found: Option<usize>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub agents: Vec<crate::ids::TrackId>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub critical: Option<CriticalSummary>,
}

/// A searched window's critical combination.
#[derive(Debug, Serialize)]
pub struct CriticalSummary {
    pub combination: u64,
    /// J under the search's weights.
    pub cost: f64,
    /// The distance term of J (m).
    pub distance: f64,
    pub accidents: u32,
    /// The validators its unroll fails (raw view).
    pub failures: Vec<&'static str>,
    /// Of the window's 2^M combinations, how many had an accident.
    pub combinations_with_accidents: u64,
    pub combinations: u64,
}

/// The whole run.
#[derive(Debug, Serialize)]
pub struct Report {
    pub dataset: String,
    pub ego: String,
    pub agents: usize,
    pub steps: usize,
    pub windows: usize,
    pub searched: usize,
    pub skipped: usize,
    /// Requested starts a scene was too short for (not among `windows`).
    pub out_of_scene: usize,
    pub with_accidents: usize,
    pub picks_written: usize,
    pub seconds: f64,
    pub rows: Vec<ReportRow>,
}

impl ReportRow {
    /// The row of one window's outcome.
    pub fn of(o: &WindowOutcome) -> ReportRow {
        let mut row = ReportRow {
            scene: o.scene,
            start_frame: o.start_frame,
            steps: o.steps,
            status: "skipped",
            found: None,
            agents: Vec::new(),
            critical: None,
        };
        match &o.result {
            WindowResult::Skipped { found, .. } => row.found = Some(*found),
            WindowResult::Searched(s) => {
                let c = &s.critical;
                row.status = "searched";
                row.agents = s.agents.clone();
                row.critical = Some(CriticalSummary {
                    combination: c.index,
                    cost: c.cost,
                    distance: c.terms.distance,
                    accidents: c.terms.accidents,
                    failures: Validator::ALL
                        .iter()
                        .filter(|v| c.metrics.fails(**v))
                        .map(Validator::as_str)
                        .collect(),
                    combinations_with_accidents: s.with_accidents,
                    combinations: s.combinations,
                });
            }
        }
        row
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_skipped_window_reports_what_it_found_under_the_contract_names() {
        let o = WindowOutcome {
            scene: 3,
            start_frame: 40,
            steps: 20,
            result: WindowResult::Skipped {
                found: 2,
                wanted: 4,
            },
        };
        let row = serde_json::to_value(ReportRow::of(&o)).expect("json");
        assert_eq!(
            row,
            serde_json::json!({
                "scene": 3, "start_frame": 40, "steps": 20, "status": "skipped", "found": 2
            })
        );
    }
}
