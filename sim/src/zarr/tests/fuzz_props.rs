//! The cargo-fuzz properties of the zarr reader (`crate::fuzzing`, run for minutes by
//! `fuzz/`) with a bounded number of proptest cases, so that every `cargo test` checks them
//! too; inputs are valid encodings broken by a few byte edits, and arbitrary bytes. Below them,
//! the inputs the fuzz targets found crashing, kept as regression tests.

use proptest::prelude::*;

use super::bad_input::tiny_contents;
use crate::fuzzing::{self, mutate};
use crate::scene::{Scene, SceneError};
use crate::zarr::blosc;
use crate::zarr::meta::{ChunkCodec, array_meta_json};
use crate::zarr::{AgentRecord, FrameRecord, Record, SceneRecord, TrafficLightFaceRecord};

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 256,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Up to eight byte edits for [`mutate`].
fn edits() -> impl Strategy<Value = Vec<(u8, usize, u8)>> {
    prop::collection::vec(any::<(u8, usize, u8)>(), 0..8)
}

fn packed<R: Record>(records: &[R]) -> Vec<u8> {
    let mut out = vec![0u8; records.len() * R::SIZE];
    for (r, b) in records.iter().zip(out.chunks_exact_mut(R::SIZE)) {
        r.encode(b).expect("encode");
    }
    out
}

/// Chunks of the tiny dataset's four arrays: raw, and blosc with and without shuffle.
fn chunks() -> Vec<Vec<u8>> {
    let c = tiny_contents();
    let raws = [
        (packed(&c.scenes), SceneRecord::SIZE),
        (packed(&c.frames), FrameRecord::SIZE),
        (packed(&c.agents), AgentRecord::SIZE),
        (packed(&c.traffic_light_faces), TrafficLightFaceRecord::SIZE),
    ];
    let mut out = Vec::new();
    for (raw, size) in raws {
        for shuffle in [true, false] {
            out.push(blosc::encode(&raw, size, shuffle).expect("encode"));
        }
        out.push(raw);
    }
    out
}

/// `[frames - 1]`, the tiny dataset's first scene's frames and its agents, raw.
fn scene_input() -> Vec<u8> {
    let c = tiny_contents();
    let mut out = vec![2u8];
    out.extend(packed(&c.frames[..3]));
    out.extend(packed(&c.agents[..6]));
    out
}

fn metadata() -> Vec<Vec<u8>> {
    let codecs = [
        ChunkCodec::Raw,
        ChunkCodec::BloscLz4 {
            shuffle: true,
            clevel: 5,
        },
    ];
    let mut out = Vec::new();
    for codec in codecs {
        out.push(array_meta_json(SceneRecord::FIELDS, 96, 2, 1, codec).into_bytes());
        out.push(array_meta_json(FrameRecord::FIELDS, 136, 6, 4, codec).into_bytes());
        out.push(array_meta_json(AgentRecord::FIELDS, 116, 12, 5, codec).into_bytes());
        out.push(array_meta_json(TrafficLightFaceRecord::FIELDS, 140, 6, 6, codec).into_bytes());
    }
    out.push(crate::zarr::meta::attrs_json().into_bytes());
    out.push(crate::zarr::meta::group_json().into_bytes());
    out
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn blosc_decode_never_panics(
        seed in any::<prop::sample::Index>(),
        e in edits(),
        raw in prop::collection::vec(any::<u8>(), 0..128),
    ) {
        let seeds = chunks();
        fuzzing::blosc_decode(&mutate(seed.get::<Vec<u8>>(&seeds), &e));
        fuzzing::blosc_decode(&raw);
    }

    #[test]
    fn blosc_round_trips(
        typesize in any::<u8>(),
        shuffle in any::<bool>(),
        // Few distinct bytes, so that LZ4 finds matches and the frames are compressed.
        data in prop::collection::vec(0u8..4, 0..4096),
    ) {
        let mut input = vec![typesize, u8::from(shuffle)];
        input.extend(data);
        fuzzing::blosc_round_trip(&input);
    }

    #[test]
    fn zarr_meta_never_panics(seed in any::<prop::sample::Index>(), e in edits()) {
        let seeds = metadata();
        fuzzing::zarr_meta(&mutate(seed.get::<Vec<u8>>(&seeds), &e));
    }

    #[test]
    fn zarr_meta_round_trips(
        len in any::<usize>(),
        chunk_len in 1usize..,
        codec in prop_oneof![
            Just(ChunkCodec::Raw),
            (any::<bool>(), any::<i64>())
                .prop_map(|(shuffle, clevel)| ChunkCodec::BloscLz4 { shuffle, clevel }),
        ],
        kind in 0usize..4,
    ) {
        fuzzing::zarr_meta_round_trip(len, chunk_len, codec, kind);
    }

    #[test]
    fn chunk_records_never_panic(seed in any::<prop::sample::Index>(), e in edits()) {
        let seeds = chunks();
        fuzzing::chunk_records(&mutate(seed.get::<Vec<u8>>(&seeds), &e));
    }

    #[test]
    fn scene_from_records_never_panics(e in edits()) {
        fuzzing::scene_from_records(&mutate(&scene_input(), &e));
    }
}

/// Writes seed inputs for the fuzz targets under `$DRFSEARCH_FUZZ_CORPUS/<target>/`
/// (`fuzz/corpus` when run from `fuzz/README.md`'s command); ignored in normal runs.
#[test]
#[ignore = "writes the fuzz seed corpus; run on demand"]
fn write_fuzz_seed_corpus() {
    let mut chunk_seeds = chunks();
    chunk_seeds.push(scene_input());
    for (target, seeds) in [
        ("blosc_decode", chunks()),
        ("chunk_records", chunk_seeds),
        ("zarr_meta", metadata()),
    ] {
        let named = seeds
            .into_iter()
            .enumerate()
            .map(|(i, s)| (format!("seed-sim-{i}"), s));
        crate::fuzzing::write_seed_corpus(target, named).expect("writing the seed corpus");
    }
}

/// `chunk_records`, 8 s into its first run (minimised): one frame record whose agent interval
/// is `[-4_035_224_753_512_906_241, 7_493_989_781_420_900_366]`, passed with the interval's
/// start as the agent offset, overflowed `end - agent_offset` in [`Scene::from_records`]
/// (a panic in debug builds, a wrapped index in release). Now an `AgentInterval` error.
#[test]
fn regression_chunk_records_agent_offset_overflow() {
    const INPUT: [u8; 137] = [
        0x20, 0x01, 0x31, 0x74, 0x80, 0x66, 0x23, 0x00, 0x94, 0xff, 0x01, 0x00, 0x5a, 0x77, 0x00,
        0x00, 0xc8, 0x0e, 0x00, 0x00, 0x58, 0x00, 0x00, 0x00, 0x68, 0x02, 0x00, 0x00, 0x78, 0x04,
        0x00, 0x00, 0x88, 0x06, 0x00, 0x00, 0x98, 0x08, 0x00, 0x00, 0xa8, 0x0a, 0x00, 0x00, 0xb8,
        0x0c, 0x00, 0x00, 0x4c, 0x63, 0x00, 0x00, 0x5c, 0x65, 0x00, 0x00, 0x6c, 0x67, 0x00, 0x3d,
        0x16, 0xc7, 0x93, 0xdc, 0x9c, 0xad, 0x94, 0x73, 0xa8, 0x9b, 0xd7, 0xe1, 0xa4, 0x72, 0xf6,
        0x85, 0x32, 0xa4, 0xc3, 0x2c, 0x29, 0x7f, 0x26, 0x8d, 0x8e, 0x35, 0x70, 0x00, 0x00, 0x00,
        0x00, 0x0a, 0x73, 0x90, 0x86, 0x40, 0x41, 0x40, 0x41, 0x41, 0x3e, 0x2e, 0xc7, 0x00, 0x00,
        0x00, 0x00, 0xff, 0x00, 0x00, 0x00, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff,
        0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x7c, 0x50, 0x00, 0x00, 0x00,
        0x00, 0x00,
    ];
    fuzzing::chunk_records(&INPUT);
    let frame = FrameRecord::decode(&INPUT[1..]).expect("frame");
    let [start, end] = frame.agent_index_interval;
    assert!(start < 0 && end > 0, "{start}..{end}");
    let record = SceneRecord {
        frame_index_interval: [0, 1],
        host: "h".into(),
        start_time: 0,
        end_time: 0,
    };
    let err = Scene::from_records(0, &record, &[frame], &[], start).expect_err("outside");
    assert!(
        matches!(err, SceneError::AgentInterval { frame: 0, .. }),
        "{err}"
    );
}

/// `chunk_records`, in the first seconds of its 600 s run (minimised): two frames with
/// timestamps 4 276 545 and `i64::MIN` overflowed the timestamp difference of the speed
/// derivation (`frame_dt`) in [`Scene::from_records`]. Now such a step falls back to the nominal
/// 10 Hz step like any implausible one.
#[test]
fn regression_chunk_records_timestamp_difference_overflow() {
    const INPUT: [u8; 273] = [
        0x41, 0x41, 0x41, 0x41, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x41, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x80, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x68, 0x68, 0x68,
        0x68, 0x68, 0x68, 0x68, 0x68, 0x68, 0x68, 0x68, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09,
        0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09,
        0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09,
        0x09, 0x09, 0x09, 0x09, 0x09, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6,
        0xc6, 0xc6, 0xc6, 0xc6, 0x09, 0x09, 0x09, 0x09, 0x00, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09,
        0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09, 0x09,
        0x09, 0x09, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0xc6, 0x09, 0x09,
        0x09, 0x09, 0x00,
    ];
    fuzzing::chunk_records(&INPUT);
    let frames: Vec<FrameRecord> = INPUT[1..1 + 2 * FrameRecord::SIZE]
        .chunks_exact(FrameRecord::SIZE)
        .map(|r| FrameRecord::decode(r).expect("frame"))
        .collect();
    assert_eq!(frames[1].timestamp, i64::MIN);
    let record = SceneRecord {
        frame_index_interval: [0, 2],
        host: "h".into(),
        start_time: 0,
        end_time: 0,
    };
    let scene = Scene::from_records(0, &record, &frames, &[], 0).expect("scene");
    assert!(scene.frames.iter().all(|f| f.ego_speed.is_finite()));
}
