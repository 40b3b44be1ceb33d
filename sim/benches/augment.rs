//! Augmentation throughput: demonstrations per second on one core, each a 40-step critical
//! window of the real sample (M = 4 DRF agents) replayed with the DRF-controlled ego and
//! checked (collisions, off-road); and the same with writing the accepted ones as a zarr.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use drfsearch_sim::augment::{
    AugmentConfig, BehaviourSet, CriticalPick, DrfEgo, demonstrate, write_demonstrations,
};
use drfsearch_sim::search::SelectionConfig;
use drfsearch_sim::testdata::require_lyft_sample;
use drfsearch_sim::zarr::ZarrDataset;

fn bench(c: &mut Criterion) {
    let source = ZarrDataset::open(require_lyft_sample()).expect("sample");
    let scene = source.load_scene(0).expect("scene");
    let cfg = AugmentConfig {
        selection: SelectionConfig {
            radius: 80.0,
            ..SelectionConfig::default()
        },
        ..AugmentConfig::default()
    };
    let behaviour = BehaviourSet::builtin()
        .get("assertive-when-followed")
        .expect("builtin");
    let ego = DrfEgo::new(behaviour.clone()).expect("valid");
    let picks: Vec<CriticalPick> = (0..8)
        .map(|k| CriticalPick {
            scene: 0,
            start_frame: 20 + 20 * k,
            steps: 40,
            agents: Vec::new(),
            m: Some(4),
            combination: (k as u64 * 5) % 16,
        })
        .collect();
    let resolved: Vec<_> = picks
        .iter()
        .map(|p| {
            let search = drfsearch_sim::scenario::ScenarioConfig::default();
            p.resolve(&scene, search.history, search.future, &cfg.selection)
                .expect("pick")
        })
        .collect();
    let mut g = c.benchmark_group("augment");
    g.sample_size(10);
    g.throughput(Throughput::Elements(picks.len() as u64));
    g.bench_function("demonstrations_1_thread", |b| {
        b.iter(|| {
            for (p, r) in picks.iter().zip(&resolved) {
                black_box(demonstrate(p, r.clone(), &ego, &cfg).expect("demo"));
            }
        })
    });
    let demos: Vec<_> = picks
        .iter()
        .zip(&resolved)
        .map(|(p, r)| demonstrate(p, r.clone(), &ego, &cfg).expect("demo"))
        .collect();
    let dir = tempfile::tempdir().expect("tmp");
    g.bench_function("write_zarr", |b| {
        b.iter(|| {
            let out = dir.path().join("aug.zarr");
            black_box(
                write_demonstrations(&out, &source, &demos, &behaviour, &cfg, true).expect("write"),
            );
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
