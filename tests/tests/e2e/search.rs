//! The exhaustive DRF search on the real sample: 2^M results, the critical pick is their
//! argmin, costs actually vary, and the result is bit-identical across runs, thread counts and
//! shard splits.

use drfsearch_sim::rollout::ScriptedEgo;
use drfsearch_sim::search::{
    SearchConfig, SearchError, SelectionConfig, SelectionError, exhaustive, run_shard,
};
use drfsearch_tests::sample_scenario;

/// Frame 10 of the sample: the scenario the CLI's example uses.
const START: usize = 10;

fn cfg(agents: usize) -> SearchConfig {
    SearchConfig {
        selection: SelectionConfig {
            agents,
            ..Default::default()
        },
        ..Default::default()
    }
}

#[test]
fn six_agents_give_64_results_and_the_pick_is_their_argmin() {
    let sc = sample_scenario(START, 40);
    let out = exhaustive(&sc, &ScriptedEgo::Replay, &cfg(6), 2).expect("search");
    assert_eq!(out.agents.len(), 6);
    assert_eq!(out.results.len(), 64);
    assert!(
        out.results
            .iter()
            .enumerate()
            .all(|(i, r)| r.index == i as u64)
    );
    let min = out
        .results
        .iter()
        .map(|r| r.cost)
        .fold(f64::INFINITY, f64::min);
    let first_min = out
        .results
        .iter()
        .position(|r| r.cost == min)
        .expect("a minimum");
    assert_eq!(out.critical, first_min as u64);
    // The behaviours matter: costs spread by hundreds of metres of summed distance.
    let max = out
        .results
        .iter()
        .map(|r| r.cost)
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(max - min > 100.0, "costs barely differ: {min} .. {max}");
    let mut costs: Vec<f64> = out.results.iter().map(|r| r.cost).collect();
    costs.sort_by(f64::total_cmp);
    costs.dedup();
    assert!(costs.len() > 32, "only {} distinct costs", costs.len());
    // J = distance - accidents with the default weights.
    for r in &out.results {
        assert_eq!(r.cost, r.terms.distance - r.terms.accidents as f64);
    }
}

#[test]
fn results_are_bit_identical_across_runs_threads_and_shards() {
    let sc = sample_scenario(START, 40);
    let policy = ScriptedEgo::Advance(1.2);
    let c = cfg(6);
    let a = exhaustive(&sc, &policy, &c, 1).expect("one thread");
    let b = exhaustive(&sc, &policy, &c, 2).expect("two threads");
    let again = exhaustive(&sc, &policy, &c, 2).expect("again");
    assert_eq!(a, b);
    assert_eq!(b, again);
    // Serialised, so even the float bits are compared.
    assert_eq!(
        serde_json::to_string(&a).ok(),
        serde_json::to_string(&b).ok()
    );
    // Uneven shards with a different batch size give the same rows.
    let small = SearchConfig {
        batch: 7,
        ..c.clone()
    };
    let mut shards = run_shard(&sc, &a.agents, &small, &policy, 0..23).expect("shard 1");
    shards.extend(run_shard(&sc, &a.agents, &small, &policy, 23..64).expect("shard 2"));
    assert_eq!(shards, a.results);
}

#[test]
fn too_many_agents_and_too_few_candidates_are_clear_errors() {
    let sc = sample_scenario(START, 40);
    let err = exhaustive(&sc, &ScriptedEgo::Replay, &cfg(13), 1).expect_err("above the limit");
    assert!(
        matches!(
            err,
            SearchError::Selection(SelectionError::TooManyAgents {
                agents: 13,
                max: 12
            })
        ),
        "{err}"
    );
    let err = exhaustive(&sc, &ScriptedEgo::Replay, &cfg(12), 1).expect_err("not enough vehicles");
    let SearchError::Selection(SelectionError::NotEnoughAgents {
        wanted: 12, found, ..
    }) = err
    else {
        panic!("unexpected error {err}")
    };
    assert!(found < 12);
    assert!(err.to_string().contains("only"), "{err}");
    let range =
        run_shard(&sc, &[], &cfg(0), &ScriptedEgo::Replay, 0..2).expect_err("range past 2^0");
    assert!(matches!(range, SearchError::Range { total: 1, .. }));
}
