//! Properties of the zarr reader on arbitrary bytes, shared by the cargo-fuzz targets (`fuzz/`,
//! nightly) and the bounded proptest tests of the normal test suite (`zarr::tests::fuzz_props`),
//! so both check the same thing. Each function takes untrusted bytes and panics only when a
//! property fails: decoding returns an error or a value, never panics, and what decodes encodes
//! back to the same bytes.
//!
//! Not a public API: hidden from the docs, only for `fuzz/` and tests.

use std::path::Path;

use crate::scene::Scene;
use crate::zarr::array::{decode_chunk_bytes, decode_records};
use crate::zarr::blosc::{self, Frame, FrameHeader, HEADER_LEN};
use crate::zarr::dataset::parse_attributes;
use crate::zarr::meta::{
    ChunkCodec, FieldSpec, array_meta_json, attrs_json_with, check_group_json, parse_array_meta,
    parse_json,
};
use crate::zarr::validate::{IntervalSpec, check_intervals};
use crate::zarr::{
    AgentRecord, FrameRecord, Record, SceneRecord, TrafficLightFaceRecord, ZarrError,
};

/// Largest uncompressed chunk a property decodes (the reader's own limit is 1 GiB; the
/// properties stay small so that a run does many executions).
pub const MAX_DECODED: usize = 1 << 22;

/// Writes `seeds` (file name, bytes) into `$DRFSEARCH_FUZZ_CORPUS/<target>/`, the corpus a
/// fuzz target starts from; nothing when the variable is unset. The crates' ignored
/// `write_fuzz_seed_corpus` tests call it (docs/DEVELOPING.md, Fuzzing).
pub fn write_seed_corpus<B: AsRef<[u8]>>(
    target: &str,
    seeds: impl IntoIterator<Item = (String, B)>,
) -> std::io::Result<()> {
    let Some(root) = std::env::var_os("DRFSEARCH_FUZZ_CORPUS") else {
        return Ok(());
    };
    let dir = std::path::PathBuf::from(root).join(target);
    std::fs::create_dir_all(&dir)?;
    for (name, bytes) in seeds {
        std::fs::write(dir.join(name), bytes)?;
    }
    Ok(())
}

/// Applies byte edits to `seed` (so proptest can start from valid encodings and break them):
/// each `(op, at, byte)` overwrites, inserts or removes the byte at `at % len`, or truncates.
pub fn mutate(seed: &[u8], edits: &[(u8, usize, u8)]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for &(op, at, byte) in edits {
        if v.is_empty() {
            v.push(byte);
            continue;
        }
        let i = at % v.len();
        match op % 4 {
            0 => v[i] ^= byte.max(1),
            1 => v.insert(i, byte),
            2 => {
                v.remove(i);
            }
            _ => v.truncate(i),
        }
    }
    v
}

fn u64_at(data: &[u8], at: usize) -> u64 {
    let mut b = [0u8; 8];
    for (k, slot) in b.iter_mut().enumerate() {
        *slot = data.get(at + k).copied().unwrap_or(0);
    }
    u64::from_le_bytes(b)
}

/// blosc decoding of an arbitrary frame: never panics; a decoded frame has exactly the size
/// asked for; decoding block by block (what a range read does) gives the same bytes, and fails
/// exactly when decoding the whole frame fails.
pub fn blosc_decode(data: &[u8]) {
    let expected = match FrameHeader::parse(data) {
        Ok(h) if h.nbytes <= MAX_DECODED => h.nbytes,
        _ => data.len(),
    };
    let _ = blosc::decode(data, expected.wrapping_add(1));
    let whole = blosc::decode(data, expected);
    let frame = Frame::parse(data, expected);
    match (&whole, &frame) {
        (Ok(out), Ok(f)) => {
            assert_eq!(out.len(), expected, "decoded size");
            let mut tmp = Vec::new();
            let mut buf = Vec::new();
            for block in 0..f.nblocks() {
                let range = f.block_range(block);
                assert!(
                    f.blocks_for(range.clone()).contains(&block),
                    "block {block}"
                );
                buf.resize(range.len(), 0);
                f.decode_block(block, &mut buf, &mut tmp)
                    .expect("a block of a decodable frame decodes");
                assert_eq!(buf, out[range], "block {block} alone");
            }
            // Any byte range: the blocks holding it are the ones overlapping it.
            if expected > 0 {
                let a = (u64_at(data, 4) as usize) % expected;
                let b = (u64_at(data, 8) as usize) % (expected + 1);
                let (lo, hi) = (a.min(b), a.max(b));
                let blocks = f.blocks_for(lo..hi);
                for block in 0..f.nblocks() {
                    let r = f.block_range(block);
                    let overlaps = r.start < hi && lo < r.end;
                    assert_eq!(
                        blocks.contains(&block),
                        overlaps,
                        "{lo}..{hi} block {block}"
                    );
                }
            }
        }
        (Err(_), Ok(f)) => {
            let mut tmp = Vec::new();
            let failed = (0..f.nblocks()).any(|block| {
                let mut buf = vec![0u8; f.block_range(block).len()];
                f.decode_block(block, &mut buf, &mut tmp).is_err()
            });
            assert!(failed, "whole decode failed but every block decodes");
        }
        (Ok(_), Err(e)) => panic!("frame decoded but its header was refused: {e}"),
        (Err(_), Err(_)) => {}
    }
    if let Err(e) = whole {
        let _ = e.to_string();
    }
}

/// blosc encoding then decoding gives back the data for any type size and shuffle mode
/// (`data[0]` is the type size, bit 0 of `data[1]` the shuffle, the rest the data), and an
/// encoded frame is never longer than the data plus the header (stored as it is otherwise).
pub fn blosc_round_trip(data: &[u8]) {
    let (Some(&typesize), Some(&mode)) = (data.first(), data.get(1)) else {
        return;
    };
    let payload = &data[2..];
    let frame = blosc::encode(payload, usize::from(typesize), mode & 1 == 1).expect("encode");
    assert!(frame.len() <= payload.len() + HEADER_LEN, "frame too long");
    let back = blosc::decode(&frame, payload.len()).expect("decode what was encoded");
    assert_eq!(back, payload);
}

/// The record types of the four arrays: name, size and dtype.
const RECORD_TYPES: [(&str, usize, &[FieldSpec]); 4] = [
    (SceneRecord::ARRAY, SceneRecord::SIZE, SceneRecord::FIELDS),
    (FrameRecord::ARRAY, FrameRecord::SIZE, FrameRecord::FIELDS),
    (AgentRecord::ARRAY, AgentRecord::SIZE, AgentRecord::FIELDS),
    (
        TrafficLightFaceRecord::ARRAY,
        TrafficLightFaceRecord::SIZE,
        TrafficLightFaceRecord::FIELDS,
    ),
];

fn names_path(e: &ZarrError, path: &Path) {
    let msg = e.to_string();
    assert!(
        msg.contains(&path.display().to_string()),
        "error does not name {}: {msg}",
        path.display()
    );
}

/// Metadata parsing of arbitrary text as a `.zarray` of each record type (structured dtypes),
/// a `.zgroup` and a `.zattrs`: never panics, errors name the file, and what parses is written
/// back (as zarr-python writes it) to a document that parses to the same value. Then the same
/// round trip from a length, chunk length and codec taken from the first bytes.
pub fn zarr_meta(data: &[u8]) {
    for (array, size, fields) in RECORD_TYPES {
        let path = Path::new(array).join(".zarray");
        match parse_array_meta(&path, data, fields) {
            Ok(m) => {
                assert!(m.chunk_len > 0, "chunk length 0 accepted");
                let text = array_meta_json(fields, size, m.len, m.chunk_len, m.codec);
                let again = parse_array_meta(&path, text.as_bytes(), fields)
                    .expect("written metadata parses");
                assert_eq!(again, m);
            }
            Err(e) => names_path(&e, &path),
        }
    }
    let group = Path::new(".zgroup");
    match parse_json(group, data) {
        Ok(m) => {
            if let Err(e) = check_group_json(group, &m) {
                names_path(&e, group);
            }
        }
        Err(e) => names_path(&e, group),
    }
    let attrs = Path::new(".zattrs");
    match parse_attributes(attrs, data) {
        Ok(m) => {
            let text = attrs_json_with(&m);
            let again = parse_attributes(attrs, text.as_bytes()).expect("written .zattrs parses");
            assert_eq!(again.get("format_version"), Some(&serde_json::json!(2)));
            for (k, v) in &m {
                if k != "format_version" && k != "labels" {
                    assert_eq!(again.get(k), Some(v), "attribute {k}");
                }
            }
        }
        Err(e) => names_path(&e, attrs),
    }
    let len = u64_at(data, 0) as usize;
    let chunk_len = (u64_at(data, 8) as usize).max(1);
    let selector = data.get(16).copied().unwrap_or(0);
    let codec = match selector % 3 {
        0 => ChunkCodec::Raw,
        s => ChunkCodec::BloscLz4 {
            shuffle: s == 2,
            clevel: u64_at(data, 17) as i64,
        },
    };
    zarr_meta_round_trip(len, chunk_len, codec, usize::from(selector / 3) % 4);
}

/// The `.zarray` written for `len` records of record type `kind` (0-3) in chunks of
/// `chunk_len` (at least 1) with `codec` parses back to exactly those values.
pub fn zarr_meta_round_trip(len: usize, chunk_len: usize, codec: ChunkCodec, kind: usize) {
    let (array, size, fields) = RECORD_TYPES[kind % 4];
    let path = Path::new(array).join(".zarray");
    let text = array_meta_json(fields, size, len, chunk_len, codec);
    let m = parse_array_meta(&path, text.as_bytes(), fields).expect("written metadata parses");
    assert_eq!((m.len, m.chunk_len, m.codec), (len, chunk_len, codec));
    // Another record type's dtype is refused, naming the file.
    let (_, _, other) = RECORD_TYPES[(kind + 1) % 4];
    let err = parse_array_meta(&path, text.as_bytes(), other).expect_err("wrong dtype accepted");
    names_path(&err, &path);
}

/// Decodes the whole records of `bytes` (a decoded chunk): never panics; each record that
/// decodes encodes back to its bytes (only a string holding a NUL, which the format cannot
/// keep, is refused by the encoder).
fn records_round_trip<R: Record>(bytes: &[u8], path: &Path) {
    let mut out: Vec<R> = Vec::new();
    match decode_records(bytes, 0, path, &mut out) {
        Ok(()) => {
            assert_eq!(out.len(), bytes.len() / R::SIZE);
            let mut enc = vec![0u8; R::SIZE];
            for (r, b) in out.iter().zip(bytes.chunks_exact(R::SIZE)) {
                match r.encode(&mut enc) {
                    Ok(()) => assert_eq!(enc, b, "record re-encodes to other bytes"),
                    Err(e) => assert!(e.problem.contains("NUL"), "encode refused: {e}"),
                }
            }
        }
        Err(e) => names_path(&e, path),
    }
}

fn chunk_of<R: Record>(chunk: &[u8]) {
    let path = Path::new(R::ARRAY).join("0");
    // As a raw chunk of its whole records.
    let whole = chunk.len() / R::SIZE * R::SIZE;
    let raw = decode_chunk_bytes(ChunkCodec::Raw, chunk[..whole].to_vec(), whole, &path)
        .expect("a raw chunk of whole records");
    records_round_trip::<R>(&raw, &path);
    if whole != chunk.len() {
        let err = decode_chunk_bytes(ChunkCodec::Raw, chunk.to_vec(), whole, &path)
            .expect_err("a raw chunk of the wrong size");
        names_path(&err, &path);
    }
    // As a blosc chunk of the records its header announces.
    let expected = match FrameHeader::parse(chunk) {
        Ok(h) if h.nbytes <= MAX_DECODED => h.nbytes / R::SIZE * R::SIZE,
        _ => R::SIZE,
    };
    let codec = ChunkCodec::BloscLz4 {
        shuffle: true,
        clevel: 5,
    };
    match decode_chunk_bytes(codec, chunk.to_vec(), expected, &path) {
        Ok(bytes) => records_round_trip::<R>(&bytes, &path),
        Err(e) => names_path(&e, &path),
    }
}

/// A chunk file to records: the bytes as a raw and as a blosc chunk of the record type whose
/// size is the blosc header's type size (else chosen by `data[0]`), never panicking, every
/// decoded record re-encoding to its bytes; then [`scene_from_records`].
pub fn chunk_records(data: &[u8]) {
    let Some(&first) = data.first() else {
        return;
    };
    let typesize = FrameHeader::parse(data).map_or(0, |h| usize::from(h.typesize));
    let kind = RECORD_TYPES
        .iter()
        .position(|(_, size, _)| *size == typesize)
        .unwrap_or(usize::from(first) % 4);
    match kind {
        0 => chunk_of::<SceneRecord>(data),
        1 => chunk_of::<FrameRecord>(data),
        2 => chunk_of::<AgentRecord>(data),
        _ => chunk_of::<TrafficLightFaceRecord>(data),
    }
    scene_from_records(data);
}

/// Records to a scene as [`crate::zarr::ZarrDataset::load_scene`] does it: `data[0] % 16 + 1`
/// raw frame records, then raw agent records; the agent intervals are checked and the scene
/// built from the agents they cover. Never panics. [`Scene::from_records`] on the records with
/// an arbitrary agent offset (unchecked intervals) must not panic either.
pub fn scene_from_records(data: &[u8]) {
    let Some(&first) = data.first() else {
        return;
    };
    let n_frames = usize::from(first % 16) + 1;
    let Some(frame_bytes) = data.get(1..1 + n_frames * FrameRecord::SIZE) else {
        return;
    };
    let agent_bytes = &data[1 + n_frames * FrameRecord::SIZE..];
    let (mut frames, mut agents) = (Vec::new(), Vec::new());
    if decode_records::<FrameRecord>(frame_bytes, 0, Path::new("frames/0"), &mut frames).is_err()
        || decode_records::<AgentRecord>(agent_bytes, 0, Path::new("agents/0"), &mut agents)
            .is_err()
    {
        return;
    }
    let record = SceneRecord {
        frame_index_interval: [0, n_frames as i64],
        host: "fuzz".into(),
        start_time: 0,
        end_time: 0,
    };
    let offset = frames[0].agent_index_interval[0];
    let _ = Scene::from_records(0, &record, &frames, &agents, offset);
    let _ = Scene::from_records(0, &record, &frames, &agents, 0);
    let spec = IntervalSpec {
        path: Path::new("frames"),
        field: "agent_index_interval",
        target: AgentRecord::ARRAY,
        target_len: agents.len(),
    };
    let Ok(covered) = check_intervals(spec, 0, frames.iter().map(|f| f.agent_index_interval))
    else {
        return;
    };
    let [start, end] = covered.unwrap_or([0, 0]);
    match Scene::from_records(0, &record, &frames, &agents[start..end], start as i64) {
        Ok(scene) => {
            assert_eq!(scene.frames.len(), n_frames);
            let seen: usize = scene.frames.iter().map(|f| f.agents.len()).sum();
            assert_eq!(seen, end - start, "agents of checked intervals");
        }
        Err(e) => {
            let _ = e.to_string();
        }
    }
}
