//! Checks of the index intervals that link scenes to frames and frames to agents and traffic
//! light faces, shared by the reader (before a scene is built) and the writer (before anything
//! is written), so both accept exactly the same datasets.
//!
//! An interval is valid when it is ordered (`start <= end`), lies inside the indexed array, and
//! starts where the previous record's interval ended (the dataset's intervals are contiguous).

use std::path::Path;

use super::error::{IntervalProblem, ZarrError};

/// Where a run of intervals comes from and what it indexes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct IntervalSpec<'a> {
    /// The array holding the records with the intervals.
    pub path: &'a Path,
    /// Interval field name, e.g. `agent_index_interval`.
    pub field: &'static str,
    /// Name of the indexed array, e.g. `agents`.
    pub target: &'static str,
    /// Length of the indexed array.
    pub target_len: usize,
}

/// Checks `intervals` of consecutive records starting at global record index `first_index`;
/// returns the overall `[start, end)` they cover (`None` when there are none).
pub(crate) fn check_intervals(
    spec: IntervalSpec<'_>,
    first_index: usize,
    intervals: impl IntoIterator<Item = [i64; 2]>,
) -> Result<Option<[usize; 2]>, ZarrError> {
    let mut covered: Option<[usize; 2]> = None;
    for (k, iv @ [start, end]) in intervals.into_iter().enumerate() {
        let fail = |problem| ZarrError::BadInterval {
            path: spec.path.to_path_buf(),
            index: first_index + k,
            field: spec.field,
            interval: iv,
            problem,
        };
        if start > end {
            return Err(fail(IntervalProblem::Reversed));
        }
        let in_range = start >= 0 && usize::try_from(end).is_ok_and(|e| e <= spec.target_len);
        if !in_range {
            return Err(fail(IntervalProblem::OutOfRange {
                target: spec.target,
                len: spec.target_len,
            }));
        }
        // In range, so both fit in usize.
        let (s, e) = (start as usize, end as usize);
        covered = match covered {
            None => Some([s, e]),
            Some([lo, prev_end]) if prev_end == s => Some([lo, e]),
            Some([_, prev_end]) => {
                return Err(fail(IntervalProblem::NotContiguous {
                    expected: prev_end as i64,
                }));
            }
        };
    }
    Ok(covered)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(len: usize) -> IntervalSpec<'static> {
        IntervalSpec {
            path: Path::new("frames"),
            field: "agent_index_interval",
            target: "agents",
            target_len: len,
        }
    }

    fn problem(r: Result<Option<[usize; 2]>, ZarrError>) -> (usize, IntervalProblem) {
        match r {
            Err(ZarrError::BadInterval { index, problem, .. }) => (index, problem),
            other => panic!("expected BadInterval, got {other:?}"),
        }
    }

    #[test]
    fn contiguous_intervals_cover_their_union() {
        let r = check_intervals(spec(10), 5, [[2, 4], [4, 4], [4, 10]]).expect("valid");
        assert_eq!(r, Some([2, 10]));
        assert_eq!(check_intervals(spec(0), 0, []).expect("empty"), None);
    }

    #[test]
    fn bad_intervals_are_named() {
        assert_eq!(
            problem(check_intervals(spec(10), 5, [[0, 4], [4, 11]])),
            (
                6,
                IntervalProblem::OutOfRange {
                    target: "agents",
                    len: 10
                }
            )
        );
        assert_eq!(
            problem(check_intervals(spec(10), 0, [[-1, 4]])).1,
            IntervalProblem::OutOfRange {
                target: "agents",
                len: 10
            }
        );
        assert_eq!(
            problem(check_intervals(spec(10), 0, [[5, 4]])).1,
            IntervalProblem::Reversed
        );
        assert_eq!(
            problem(check_intervals(spec(10), 0, [[0, 4], [5, 6]])),
            (1, IntervalProblem::NotContiguous { expected: 4 })
        );
    }
}
