//! The reference a distributed run is checked against: the results a coordinator's database
//! holds for a batch, and the same scenes searched in process on one thread, each scene's
//! whole range decoded from the in-process lease the coordinator builds from the stored window
//! and settings ([`drfsearch_coordinator::service::lease::in_process_lease`]) by the worker's
//! own lease decoding, so both sides read the stored inputs identically.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use drfsearch_coordinator::store::leases::LeaseAudit;
use drfsearch_coordinator::{BatchId, Coordinator};
use drfsearch_proto::convert::columns::drop_unkept_series;
use drfsearch_proto::v1 as pb;
use drfsearch_sim::search::{CombinationResult, SearchError, run_shard_profiled};
use drfsearch_worker::service::policy_cache::PolicyCache;
use drfsearch_worker::service::{ShardError, ShardTask};
use prost::Message;

/// Why the reference could not be read or computed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Coordinator(#[from] drfsearch_coordinator::Error),
    #[error("connecting to the coordinator at {url}: {source}")]
    Connect {
        url: String,
        source: tonic::transport::Error,
    },
    /// A lease the coordinator built that the worker's decoding refuses, or a policy that
    /// cannot be fetched or loaded.
    #[error(transparent)]
    Shard(#[from] ShardError),
    #[error(transparent)]
    Search(#[from] SearchError),
    #[error("stored result {index} of scene {scene}: {reason}")]
    StoredResult {
        scene: String,
        index: u64,
        reason: String,
    },
    #[error("the policy cache's folder: {0}")]
    CacheDir(std::io::Error),
}

/// Every scene's stored results in submission order, each scene's in index order. One more
/// row than a scene has is asked for, so a duplicate would show as an extra row.
pub async fn stored_results(
    c: &Coordinator,
    batch: &BatchId,
) -> Result<Vec<Vec<CombinationResult>>, Error> {
    let mut out = Vec::new();
    for s in c.store.scenes(batch).await? {
        let limit = u32::try_from(s.total_combinations + 1).unwrap_or(u32::MAX);
        let stored = c.store.scene_results(s.id, 0, limit, false).await?;
        let decoded = stored
            .iter()
            .map(|r| {
                CombinationResult::try_from(r).map_err(|e| Error::StoredResult {
                    scene: s.id.to_string(),
                    index: r.index,
                    reason: e.to_string(),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        out.push(decoded);
    }
    Ok(out)
}

/// Every shard's leases, attempts and outcomes of a batch, as the database recorded them.
pub async fn lease_audit(c: &Coordinator, batch: &BatchId) -> Result<LeaseAudit, Error> {
    Ok(c.store.lease_audit(batch).await?)
}

/// A batch searched in process: its time, results and what its unrolls did.
#[derive(Debug)]
pub struct InProcess {
    /// Seconds in the unrolls alone (the leases' decoding and the policy download excluded).
    pub seconds: f64,
    /// Every scene's results in index order, scenes in submission order.
    pub results: Vec<Vec<CombinationResult>>,
    /// Combination steps and distinct worlds stepped, summed over the scenes.
    pub combination_steps: u64,
    pub worlds_stepped: u64,
}

/// The batch's scenes searched in process on this thread: each scene's whole range in one
/// `run_shard` call in batches of `unroll_batch` combinations (the worker's `--batch`), the
/// policy fetched from the coordinator at `url` as a worker fetches it and run with `threads`
/// forward-pass threads. Blocks the runtime thread while unrolling (`block_in_place`: a
/// multi-threaded runtime is required).
pub async fn in_process(
    c: &Coordinator,
    batch: &BatchId,
    url: &str,
    threads: usize,
    unroll_batch: usize,
) -> Result<InProcess, Error> {
    let mut work = crate::loopback::work_client(url).await?;
    let cache_dir = tempfile::tempdir().map_err(Error::CacheDir)?;
    let cache = PolicyCache::new(cache_dir.path().to_path_buf(), threads);
    let mut tasks = Vec::new();
    for s in c.store.scenes(batch).await? {
        let wire = drfsearch_coordinator::service::lease::in_process_lease(
            c,
            s.id,
            0..s.total_combinations,
        )
        .await?;
        tasks.push(ShardTask::from_lease(&wire, unroll_batch)?);
    }
    let mut elapsed = Duration::ZERO;
    let mut out = InProcess {
        seconds: 0.0,
        results: Vec::new(),
        combination_steps: 0,
        worlds_stepped: 0,
    };
    for t in tasks {
        let policy = cache.get(&t.policy, &mut work).await?;
        let started = Instant::now();
        // On one thread, as a worker unrolls a shard (its policy's products included).
        let (mut results, profile) = tokio::task::block_in_place(|| {
            drfsearch_worker::policy::on_one_thread(|| {
                run_shard_profiled(
                    &t.scenario,
                    &t.agents,
                    &t.config,
                    policy.as_ref(),
                    t.range.clone(),
                )
            })
        })?;
        elapsed += started.elapsed();
        // Compared with what the store keeps: the series of the batch's most critical only.
        drop_unkept_series(&mut results, t.series);
        out.results.push(results);
        out.combination_steps += profile.unroll.instance_steps;
        out.worlds_stepped += profile.unroll.worlds_stepped;
    }
    out.seconds = elapsed.as_secs_f64();
    Ok(out)
}

/// Stored results checked against the in-process search's, scene by scene (both in
/// submission order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Comparison {
    /// Results the in-process search has.
    pub expected: usize,
    /// Results stored.
    pub checked: usize,
    /// Stored results bit-identical to the in-process ones ([`same_bits`]: 0.0 and -0.0
    /// differ, and a NaN equals only the same NaN, where `==` on floats says otherwise).
    pub equal: usize,
    /// In-process results with no stored result of that scene and combination.
    pub lost: usize,
    /// Stored results the in-process search has no such combination (or scene) for.
    pub unexpected: usize,
}

impl Comparison {
    /// Every expected result stored, bit-identical, and nothing else stored.
    pub fn is_exact(&self) -> bool {
        self.lost == 0 && self.unexpected == 0 && self.equal == self.expected
    }
}

/// Whether two results are the same bits. Their prost encodings alone cannot say: proto3
/// leaves a zero `double` out whatever its sign, so 0.0 and -0.0 encode alike; their JSON
/// forms keep the sign but write every NaN and infinity as `null`. Together they tell every
/// two values apart.
pub fn same_bits(a: &CombinationResult, b: &CombinationResult) -> bool {
    let wire = |r: &CombinationResult| pb::CombinationResult::from(r).encode_to_vec();
    let json = |r: &CombinationResult| serde_json::to_vec(r).ok();
    wire(a) == wire(b) && json(a) == json(b)
}

/// Compares `stored` with `inproc`, result by result, by [`same_bits`].
pub fn compare(stored: &[Vec<CombinationResult>], inproc: &[Vec<CombinationResult>]) -> Comparison {
    let mut check = Comparison {
        expected: inproc.iter().map(Vec::len).sum(),
        checked: stored.iter().map(Vec::len).sum(),
        equal: 0,
        lost: 0,
        unexpected: 0,
    };
    for (i, want) in inproc.iter().enumerate() {
        let got: BTreeMap<u64, &CombinationResult> = stored
            .get(i)
            .map_or(&[][..], Vec::as_slice)
            .iter()
            .map(|r| (r.index, r))
            .collect();
        let wanted: BTreeSet<u64> = want.iter().map(|w| w.index).collect();
        check.unexpected += got.keys().filter(|k| !wanted.contains(k)).count();
        for w in want {
            match got.get(&w.index) {
                None => check.lost += 1,
                Some(r) if same_bits(r, w) => check.equal += 1,
                Some(_) => {}
            }
        }
    }
    check.unexpected += stored[inproc.len().min(stored.len())..]
        .iter()
        .map(Vec::len)
        .sum::<usize>();
    check
}

#[cfg(test)]
mod tests {
    use drfsearch_sim::metrics::Metrics;
    use drfsearch_sim::search::CostTerms;

    use super::*;

    fn result(index: u64, cost: f64) -> CombinationResult {
        CombinationResult {
            index,
            terms: CostTerms {
                distance: cost,
                accidents: 0,
            },
            cost,
            metrics: Metrics {
                steps: 0,
                collisions: vec![None],
                displacement_error: vec![0.0],
                distance_to_reference: vec![],
                speed_difference: vec![0.0],
                failures: vec![],
                intervention: None,
                driven_distance: 0.0,
                driven_distance_before_intervention: 0.0,
                ego_risk: vec![],
                aggressive_driving: false,
                contacts: vec![],
            },
        }
    }

    #[test]
    fn identical_results_are_exact() {
        let a = vec![vec![result(0, 1.5), result(1, -2.0)], vec![result(0, 0.0)]];
        let c = compare(&a, &a);
        assert!(c.is_exact(), "{c:?}");
        assert_eq!((c.expected, c.checked, c.equal), (3, 3, 3));
    }

    #[test]
    fn a_sign_of_zero_a_lost_and_an_extra_result_are_each_found() {
        let want = vec![vec![result(0, 0.0), result(1, 1.0)], vec![result(0, 2.0)]];
        // -0.0 == 0.0 for `==`, and for the prost encoding (a zero double is left out).
        let signed = vec![vec![result(0, -0.0), result(1, 1.0)], vec![result(0, 2.0)]];
        assert_eq!(signed, want, "PartialEq cannot tell them apart");
        let wire = |r: &CombinationResult| pb::CombinationResult::from(r).encode_to_vec();
        assert_eq!(wire(&signed[0][0]), wire(&want[0][0]), "nor can prost");
        let c = compare(&signed, &want);
        assert_eq!((c.equal, c.lost, c.unexpected), (2, 0, 0));
        assert!(!c.is_exact());
        // Combination 1 of the first scene missing, one unknown combination and one extra
        // scene stored.
        let odd = vec![
            vec![result(0, 0.0), result(7, 1.0)],
            vec![result(0, 2.0)],
            vec![result(0, 3.0)],
        ];
        let c = compare(&odd, &want);
        assert_eq!((c.equal, c.lost, c.unexpected), (2, 1, 2), "{c:?}");
    }
}
