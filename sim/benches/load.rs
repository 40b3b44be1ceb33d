//! Loading benchmarks on the real Lyft sample: opening the dataset and building its scene, and
//! decoding one blosc-LZ4 agents chunk (20 000 records, 2.3 MB) with our own blosc reader.
//!
//! `cargo bench -p drfsearch-sim --bench load`. Target: a whole scene (open + `load_scene(0)`)
//! in under 20 ms. `DRFSEARCH_LYFT_SAMPLE` points the benchmark at another dataset.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use drfsearch_sim::zarr::{AgentRecord, Record, ZarrDataset, blosc};

fn bench_load(c: &mut Criterion) {
    let path = drfsearch_sim::testdata::require_lyft_sample();

    c.bench_function("open + load_scene(0)", |b| {
        b.iter(|| {
            let ds = ZarrDataset::open(black_box(&path)).expect("open");
            black_box(ds.load_scene(0).expect("scene 0"))
        })
    });

    c.bench_function("open + read_all", |b| {
        b.iter(|| {
            let ds = ZarrDataset::open(black_box(&path)).expect("open");
            black_box(ds.read_all().expect("read_all"))
        })
    });

    // One chunk: the blosc frame is read once; only the decode is timed.
    let ds = ZarrDataset::open(&path).expect("open");
    let agents = ds.agents_array();
    let frame = std::fs::read(agents.chunk_path(0)).expect("agents chunk 0");
    let nbytes = agents.chunk_len() * AgentRecord::SIZE;
    let mut group = c.benchmark_group("agents chunk 0");
    group.throughput(Throughput::Bytes(nbytes as u64));
    group.bench_function("blosc decode", |b| {
        b.iter(|| black_box(blosc::decode(black_box(&frame), nbytes).expect("decode")))
    });
    group.bench_function("blosc decode + records", |b| {
        b.iter(|| {
            let bytes = blosc::decode(black_box(&frame), nbytes).expect("decode");
            let records: Vec<AgentRecord> = bytes
                .chunks_exact(AgentRecord::SIZE)
                .map(|r| AgentRecord::decode(r).expect("record"))
                .collect();
            black_box(records)
        })
    });
    group.finish();
}

criterion_group!(benches, bench_load);
criterion_main!(benches);
