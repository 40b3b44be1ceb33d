//! Broken datasets give the right error variant naming the broken file, never a panic.
//!
//! Each case starts from a small valid dataset written to a temporary folder (or a copy of the
//! sample, for real blosc chunks) and breaks one thing; the shared sample is never modified.

use std::path::{Path, PathBuf};

use crate::scene::SceneError;
use crate::testdata::require_lyft_sample;
use crate::zarr::blosc::BloscError;
use crate::zarr::{
    AgentRecord, ChunkSizes, Compression, DatasetContents, FrameRecord, IntervalProblem, Record,
    SceneRecord, TrafficLightFaceRecord, WriteOptions, ZarrDataset, ZarrError, write_dataset,
};

const IDENTITY: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Two scenes of three frames, two agents and one traffic light face per frame.
pub(super) fn tiny_contents() -> DatasetContents {
    let mut c = DatasetContents::default();
    for s in 0..2i64 {
        c.scenes.push(SceneRecord {
            frame_index_interval: [3 * s, 3 * s + 3],
            host: format!("host-{s}"),
            start_time: s,
            end_time: s + 1,
        });
    }
    for f in 0..6i64 {
        c.frames.push(FrameRecord {
            timestamp: f * 100_000_000,
            agent_index_interval: [2 * f, 2 * f + 2],
            traffic_light_faces_index_interval: [f, f + 1],
            ego_translation: [f as f64, 0.0, 0.0],
            ego_rotation: IDENTITY,
        });
        for k in 0..2u64 {
            let mut labels = [0.0; 17];
            labels[3] = 1.0;
            c.agents.push(AgentRecord {
                centroid: [f as f64, 5.0 * k as f64],
                extent: [4.0, 2.0, 1.5],
                yaw: 0.0,
                velocity: [0.0, 0.0],
                track_id: k + 1,
                label_probabilities: labels,
            });
        }
        c.traffic_light_faces.push(TrafficLightFaceRecord {
            face_id: format!("face{f}"),
            traffic_light_id: "light".into(),
            traffic_light_face_status: [1.0, 0.0, 0.0],
        });
    }
    c
}

/// Writes `contents` into a fresh temporary folder; keep the `TempDir` alive while using it.
fn write_tiny(compression: Compression) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("tiny.zarr");
    let options = WriteOptions {
        compression,
        chunks: ChunkSizes {
            scenes: 2,
            frames: 4,
            agents: 5,
            traffic_light_faces: 4,
        },
        overwrite: false,
    };
    write_dataset(&dir, &tiny_contents(), &options).expect("write tiny");
    (tmp, dir)
}

/// A copy of the real sample (real blosc chunks) in a temporary folder.
fn copy_sample() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dst = tmp.path().join("sample.zarr");
    copy_dir(&require_lyft_sample(), &dst);
    (tmp, dst)
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).expect("mkdir");
    for entry in std::fs::read_dir(src).expect("read_dir") {
        let entry = entry.expect("entry");
        let to = dst.join(entry.file_name());
        if entry.file_type().expect("type").is_dir() {
            copy_dir(&entry.path(), &to);
        } else {
            std::fs::copy(entry.path(), &to).expect("copy");
            // The shared sample is read-only; the copy must be writable.
            let mut perms = std::fs::metadata(&to).expect("meta").permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perms.set_readonly(false);
            std::fs::set_permissions(&to, perms).expect("chmod");
        }
    }
}

/// Overwrites bytes of a file at `offset`.
fn patch(path: &Path, offset: usize, bytes: &[u8]) {
    let mut data = std::fs::read(path).expect("read");
    data[offset..offset + bytes.len()].copy_from_slice(bytes);
    std::fs::write(path, data).expect("write");
}

fn edit_text(path: &Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(path).expect("read");
    assert!(text.contains(from), "{} lacks {from:?}", path.display());
    std::fs::write(path, text.replacen(from, to, 1)).expect("write");
}

/// Replaces the JSON value at `key` (top level) of a metadata file.
fn set_json(path: &Path, key: &str, value: serde_json::Value) {
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json");
    v[key] = value;
    std::fs::write(path, v.to_string()).expect("write");
}

/// The error of opening and reading everything in `dir`.
fn read_err(dir: &Path) -> ZarrError {
    let result = ZarrDataset::open(dir).and_then(|ds| {
        ds.read_all()?;
        ds.load_scene(0)
    });
    result.expect_err("reading a broken dataset must fail")
}

#[test]
fn tiny_dataset_is_valid_in_both_compressions() {
    for compression in [Compression::Raw, Compression::default()] {
        let (_tmp, dir) = write_tiny(compression);
        let ds = ZarrDataset::open(&dir).expect("open");
        assert_eq!(ds.read_all().expect("read"), tiny_contents());
        let scene = ds.load_scene(1).expect("scene 1");
        assert_eq!(scene.host, "host-1");
        assert_eq!(scene.frames.len(), 3);
        assert_eq!(scene.frames[0].agents[1].position.y, 5.0);
    }
}

#[test]
fn truncated_blosc_chunk() {
    let (_tmp, dir) = copy_sample();
    let chunk = dir.join("agents/1");
    let data = std::fs::read(&chunk).expect("read");
    std::fs::write(&chunk, &data[..data.len() / 2]).expect("truncate");
    let err = read_err(&dir);
    assert!(
        matches!(&err, ZarrError::CorruptChunk { path, cause: BloscError::LengthMismatch { .. } } if *path == chunk),
        "{err}"
    );
    assert!(err.to_string().contains("agents/1"), "{err}");

    // Cut down to a few bytes: shorter than a header.
    std::fs::write(&chunk, &data[..7]).expect("truncate");
    assert!(matches!(
        read_err(&dir),
        ZarrError::CorruptChunk {
            cause: BloscError::TooShort { len: 7 },
            ..
        }
    ));
}

/// The example: `agents/0` cut to 1000 bytes. Loaded as the coordinator loads a
/// referenced scene, the chain (anyhow's `{:#}`) names the chunk and the blosc problem once each.
#[test]
fn a_truncated_chunk_error_says_each_part_once() {
    let (_tmp, dir) = copy_sample();
    let chunk = dir.join("agents/0");
    let data = std::fs::read(&chunk).expect("read");
    std::fs::write(&chunk, &data[..1000]).expect("truncate");
    let ds = ZarrDataset::open(&dir).expect("open");
    let err = crate::source::load_scene(&ds, 0).expect_err("truncated");
    let chain = crate::testdata::error_chain(&err);
    assert!(
        chain[0].contains("agents/0: corrupt chunk: header says the frame is"),
        "{chain:?}"
    );
    assert!(chain[0].ends_with("bytes but it is 1000"), "{chain:?}");
    crate::testdata::assert_chain_says_once(&err, "header says the frame is");
    crate::testdata::assert_chain_says_once(&err, "agents/0");
}

#[test]
fn damage_outside_the_needed_blocks_is_not_read() {
    // Agents 20 000..20 802 all sit in block 0 of `agents/1`; the other blocks are padding.
    let (_tmp, dir) = copy_sample();
    let chunk = dir.join("agents/1");
    let data = std::fs::read(&chunk).expect("read");
    let block5 = u32::from_le_bytes([data[36], data[37], data[38], data[39]]) as usize;
    patch(&chunk, block5, &0x00ff_ffffu32.to_le_bytes());
    let ds = ZarrDataset::open(&dir).expect("open");
    assert_eq!(ds.load_scene(0).expect("scene").frames.len(), 248);
    assert!(matches!(
        ds.agents_array().decode_chunk(1),
        Err(ZarrError::CorruptChunk {
            cause: BloscError::Truncated { block: 5, .. },
            ..
        })
    ));
}

#[test]
fn truncated_raw_chunk() {
    let (_tmp, dir) = write_tiny(Compression::Raw);
    let chunk = dir.join("frames/1");
    let data = std::fs::read(&chunk).expect("read");
    std::fs::write(&chunk, &data[..100]).expect("truncate");
    let err = read_err(&dir);
    assert!(
        matches!(&err, ZarrError::ChunkSize { path, expected: 544, actual: 100 } if *path == chunk),
        "{err}"
    );
}

#[test]
fn corrupt_blosc_header_and_stream() {
    let (_tmp, dir) = copy_sample();
    let chunk = dir.join("frames/0");
    let original = std::fs::read(&chunk).expect("read");

    patch(&chunk, 0, &[7]);
    assert!(matches!(
        read_err(&dir),
        ZarrError::CorruptChunk {
            cause: BloscError::UnsupportedVersion { version: 7 },
            ..
        }
    ));

    // nbytes that does not match the chunk shape.
    std::fs::write(&chunk, &original).expect("restore");
    patch(&chunk, 4, &1000u32.to_le_bytes());
    assert!(matches!(
        read_err(&dir),
        ZarrError::CorruptChunk {
            cause: BloscError::UnexpectedSize { header: 1000, .. },
            ..
        }
    ));

    // Block 0's compressed size pointing far past the end (numcodecs compresses blocks in
    // parallel, so block 0 is not necessarily stored first: follow its start offset).
    std::fs::write(&chunk, &original).expect("restore");
    let first =
        u32::from_le_bytes([original[16], original[17], original[18], original[19]]) as usize;
    patch(&chunk, first, &0x00ff_ffffu32.to_le_bytes());
    let err = read_err(&dir);
    assert!(
        matches!(
            &err,
            ZarrError::CorruptChunk {
                cause: BloscError::Truncated { block: 0, .. },
                ..
            }
        ),
        "{err}"
    );

    // A compressed size that is plausible but wrong: LZ4 sees a cut stream.
    std::fs::write(&chunk, &original).expect("restore");
    let csize = u32::from_le_bytes([
        original[first],
        original[first + 1],
        original[first + 2],
        original[first + 3],
    ]);
    patch(&chunk, first, &(csize / 2).to_le_bytes());
    let err = read_err(&dir);
    assert!(
        matches!(
            &err,
            ZarrError::CorruptChunk {
                cause: BloscError::Lz4 { block: 0, .. } | BloscError::BlockSize { block: 0, .. },
                ..
            }
        ),
        "{err}"
    );

    // Random damage anywhere in any chunk never panics.
    for (file, step) in [("agents/0", 4099usize), ("frames/0", 211), ("scenes/0", 37)] {
        let path = dir.join(file);
        std::fs::write(&chunk, &original).expect("restore");
        let good = std::fs::read(&path).expect("read");
        for at in (0..good.len()).step_by(step).take(60) {
            let mut bad = good.clone();
            bad[at] = bad[at].wrapping_add(0x5b);
            std::fs::write(&path, &bad).expect("write");
            let _ = ZarrDataset::open(&dir).and_then(|ds| ds.load_scene(0));
        }
        std::fs::write(&path, &good).expect("restore");
    }
}

#[test]
fn wrong_dtype_in_zarray() {
    let (_tmp, dir) = write_tiny(Compression::default());
    let meta = dir.join("agents/.zarray");
    // yaw stored as f8 shifts every later offset.
    let text = std::fs::read_to_string(&meta).expect("read");
    let yaw_f8 = text.replacen(
        "\"yaw\",\n            \"<f4\"",
        "\"yaw\",\n            \"<f8\"",
        1,
    );
    assert_ne!(yaw_f8, text);
    std::fs::write(&meta, yaw_f8).expect("write");
    let err = read_err(&dir);
    assert!(
        matches!(&err, ZarrError::UnsupportedDtype { path, problem } if *path == meta && problem.contains("byte offset 28")),
        "{err}"
    );

    // A renamed field.
    std::fs::write(&meta, text.replacen("track_id", "track", 1)).expect("write");
    assert!(matches!(read_err(&dir), ZarrError::UnsupportedDtype { path, .. } if path == meta));

    // A plain (non-structured) dtype.
    std::fs::write(&meta, &text).expect("restore");
    set_json(&meta, "dtype", serde_json::json!("<f8"));
    assert!(matches!(read_err(&dir), ZarrError::UnsupportedDtype { path, .. } if path == meta));

    // A wrong string length in the scenes' host.
    std::fs::write(&meta, &text).expect("restore");
    let scenes = dir.join("scenes/.zarray");
    edit_text(&scenes, "<U16", "<U8");
    assert!(matches!(read_err(&dir), ZarrError::UnsupportedDtype { path, .. } if path == scenes));
}

#[test]
fn broken_or_invalid_zarray() {
    let (_tmp, dir) = write_tiny(Compression::default());
    let meta = dir.join("frames/.zarray");
    let text = std::fs::read_to_string(&meta).expect("read");
    std::fs::write(&meta, &text[..text.len() - 20]).expect("write");
    let err = read_err(&dir);
    assert!(
        matches!(&err, ZarrError::InvalidMetadata { path, problem } if *path == meta && problem.contains("broken JSON")),
        "{err}"
    );
    assert!(err.to_string().contains("frames/.zarray"), "{err}");

    for (key, value) in [
        ("shape", serde_json::json!([6, 2])),
        ("chunks", serde_json::json!("many")),
        ("zarr_format", serde_json::json!(3)),
        ("order", serde_json::json!("F")),
    ] {
        std::fs::write(&meta, &text).expect("restore");
        set_json(&meta, key, value);
        let err = read_err(&dir);
        assert!(
            matches!(&err, ZarrError::InvalidMetadata { path, .. } if *path == meta),
            "{key}: {err}"
        );
    }
    std::fs::write(&meta, "[1, 2]").expect("write");
    assert!(matches!(read_err(&dir), ZarrError::InvalidMetadata { .. }));

    // Absurd sizes give errors, not huge allocations.
    std::fs::write(&meta, &text).expect("restore");
    set_json(&meta, "chunks", serde_json::json!([1_000_000_000_000u64]));
    assert!(matches!(read_err(&dir), ZarrError::InvalidMetadata { path, .. } if path == meta));
    std::fs::write(&meta, &text).expect("restore");
    set_json(
        &meta,
        "shape",
        serde_json::json!([1_000_000_000_000_000u64]),
    );
    let err = read_err(&dir);
    assert!(
        matches!(&err, ZarrError::Missing { path, what: "chunk file" } if path.ends_with("frames/2")),
        "{err}"
    );
}

#[test]
fn missing_metadata_files() {
    let (_tmp, dir) = write_tiny(Compression::Raw);
    std::fs::remove_file(dir.join("frames/.zarray")).expect("rm");
    let err = read_err(&dir);
    assert!(
        matches!(&err, ZarrError::Missing { path, what: ".zarray" } if path.ends_with("frames/.zarray")),
        "{err}"
    );
    std::fs::remove_file(dir.join(".zgroup")).expect("rm");
    let err = read_err(&dir);
    assert_eq!(
        err.to_string(),
        format!("{}: not a Lyft zarr dataset (no .zgroup)", dir.display())
    );
    let missing = dir.join("no-such-dataset");
    assert_eq!(
        read_err(&missing).to_string(),
        format!(
            "{}: not a Lyft zarr dataset (no such file or folder)",
            missing.display()
        )
    );
}

/// A file given where a dataset folder belongs (`--data README.md`) says what was expected
/// there, not the operating system's "Not a directory".
#[test]
fn a_file_is_not_a_dataset() {
    let tmp = tempfile::tempdir().expect("tmp");
    let file = tmp.path().join("README.md");
    std::fs::write(&file, "# not a dataset").expect("write");
    let err = read_err(&file);
    assert_eq!(
        err.to_string(),
        format!("{}: not a Lyft zarr dataset (no .zgroup)", file.display())
    );
    assert!(matches!(err, ZarrError::NotADataset { .. }), "{err:?}");
}

/// The folder a dataset was unpacked in (`lyft-sample/` holding `single_scene.zarr`, a
/// download's `scenes/` holding `sample.zarr`) names the datasets it holds, one or two levels
/// down, as the one to pass instead.
#[test]
fn a_folder_holding_a_dataset_names_it() {
    let (tmp, dir) = write_tiny(Compression::Raw);
    let err = read_err(tmp.path());
    assert_eq!(
        err.to_string(),
        format!(
            "{}: not a Lyft zarr dataset (no .zgroup; it holds the dataset {}: pass that folder)",
            tmp.path().display(),
            dir.display()
        )
    );
    let outer = tempfile::tempdir().expect("tmp");
    let nested = outer.path().join("scenes");
    std::fs::create_dir(&nested).expect("mkdir");
    for name in ["b.zarr", "a.zarr"] {
        copy_dir(&dir, &nested.join(name));
    }
    std::fs::create_dir(outer.path().join("aerial_map")).expect("mkdir");
    let err = read_err(outer.path());
    assert_eq!(
        err.to_string(),
        format!(
            "{}: not a Lyft zarr dataset (no .zgroup; it holds the datasets {}, {}: pass one \
             of those folders)",
            outer.path().display(),
            nested.join("a.zarr").display(),
            nested.join("b.zarr").display()
        )
    );
}

#[test]
fn unsupported_codecs() {
    let (_tmp, dir) = write_tiny(Compression::default());
    let meta = dir.join("agents/.zarray");
    let text = std::fs::read_to_string(&meta).expect("read");
    for (from, to, expect) in [
        ("\"lz4\"", "\"zstd\"", "zstd"),
        ("\"shuffle\": 1", "\"shuffle\": 2", "bit shuffle"),
        ("\"blosc\"", "\"zlib\"", "zlib"),
    ] {
        std::fs::write(&meta, text.replacen(from, to, 1)).expect("write");
        let err = read_err(&dir);
        assert!(
            matches!(&err, ZarrError::UnsupportedCodec { path, codec } if *path == meta && codec.contains(expect)),
            "{from}: {err}"
        );
    }
    std::fs::write(&meta, &text).expect("restore");
    set_json(
        &meta,
        "filters",
        serde_json::json!([{"id": "delta", "dtype": "<i8"}]),
    );
    assert!(matches!(read_err(&dir), ZarrError::UnsupportedCodec { path, .. } if path == meta));

    // The frame itself says zstd even though the metadata says lz4.
    std::fs::write(&meta, &text).expect("restore");
    let chunk = dir.join("agents/0");
    let flags = std::fs::read(&chunk).expect("read")[2];
    patch(&chunk, 2, &[(flags & 0x1f) | (4 << 5)]);
    let err = read_err(&dir);
    assert!(
        matches!(&err, ZarrError::CorruptChunk { path, cause: BloscError::Unsupported { .. } } if *path == chunk),
        "{err}"
    );
    assert!(err.to_string().contains("zstd"), "{err}");
}

/// Byte offset of frame record `index` in a raw frames chunk of 4 frames.
fn frame_offset(index: usize) -> usize {
    (index % 4) * FrameRecord::SIZE
}

#[test]
fn frame_agent_interval_past_the_agents_array() {
    let (_tmp, dir) = write_tiny(Compression::Raw);
    // Frame 5 (chunk 1, second record): agent interval end 10+2 -> 13, past the 12 agents.
    patch(
        &dir.join("frames/1"),
        frame_offset(5) + 16,
        &13i64.to_le_bytes(),
    );
    let ds = ZarrDataset::open(&dir).expect("open");
    assert!(ds.load_scene(0).is_ok(), "scene 0 does not touch frame 5");
    let err = ds.load_scene(1).expect_err("scene 1");
    assert!(
        matches!(
            &err,
            ZarrError::BadInterval {
                path,
                index: 5,
                field: "agent_index_interval",
                interval: [10, 13],
                problem: IntervalProblem::OutOfRange { target: "agents", len: 12 },
            } if path.ends_with("frames")
        ),
        "{err}"
    );
    assert!(matches!(
        ds.read_all(),
        Err(ZarrError::BadInterval { index: 5, .. })
    ));
}

#[test]
fn frame_intervals_not_contiguous_or_reversed() {
    let (_tmp, dir) = write_tiny(Compression::Raw);
    let frames0 = dir.join("frames/0");
    // Frame 1 starts at 3 instead of 2.
    patch(&frames0, frame_offset(1) + 8, &3i64.to_le_bytes());
    let ds = ZarrDataset::open(&dir).expect("open");
    assert!(matches!(
        ds.load_scene(0),
        Err(ZarrError::BadInterval {
            index: 1,
            problem: IntervalProblem::NotContiguous { expected: 2 },
            ..
        })
    ));
    // Frame 2's traffic-light interval reversed.
    let (_tmp2, dir) = write_tiny(Compression::Raw);
    patch(
        &dir.join("frames/0"),
        frame_offset(2) + 24,
        &9i64.to_le_bytes(),
    );
    let ds = ZarrDataset::open(&dir).expect("open");
    assert!(matches!(
        ds.load_scene(0),
        Err(ZarrError::BadInterval {
            index: 2,
            field: "traffic_light_faces_index_interval",
            problem: IntervalProblem::Reversed,
            ..
        })
    ));
}

#[test]
fn scene_frame_interval_past_the_frames_array() {
    let (_tmp, dir) = write_tiny(Compression::Raw);
    // Scene 1's frame interval end 6 -> 7 (scenes chunk 0 holds both scenes, 96 bytes each).
    patch(&dir.join("scenes/0"), 96 + 8, &7i64.to_le_bytes());
    let ds = ZarrDataset::open(&dir).expect("open");
    let err = ds.load_scene(1).expect_err("scene 1");
    assert!(
        matches!(
            &err,
            ZarrError::BadInterval {
                path,
                index: 1,
                field: "frame_index_interval",
                interval: [3, 7],
                problem: IntervalProblem::OutOfRange { target: "frames", len: 6 },
            } if path.ends_with("scenes")
        ),
        "{err}"
    );
    assert!(err.to_string().contains("scenes"), "{err}");
}

#[test]
fn empty_scene_and_non_finite_pose_are_scene_errors() {
    let (_tmp, dir) = write_tiny(Compression::Raw);
    // Scene 0 becomes [0, 0); scene 1 then no longer follows on, but scene 0 alone is checked.
    patch(&dir.join("scenes/0"), 8, &0i64.to_le_bytes());
    let ds = ZarrDataset::open(&dir).expect("open");
    assert!(matches!(
        ds.load_scene(0),
        Err(ZarrError::Scene {
            cause: SceneError::Empty { scene: 0 },
            ..
        })
    ));
    assert!(matches!(
        ds.read_all(),
        Err(ZarrError::BadInterval {
            index: 1,
            problem: IntervalProblem::NotContiguous { expected: 0 },
            ..
        })
    ));
    patch(
        &dir.join("frames/1"),
        frame_offset(4) + 40,
        &f64::NAN.to_le_bytes(),
    );
    // A fresh open: the first one has the old chunk cached.
    let ds = ZarrDataset::open(&dir).expect("open");
    assert!(matches!(
        ds.load_scene(1),
        Err(ZarrError::Scene {
            cause: SceneError::NonFiniteEgo { scene: 1, frame: 1 },
            ..
        })
    ));
}

#[test]
fn scene_index_out_of_range() {
    let ds = ZarrDataset::open(require_lyft_sample()).expect("open");
    let err = ds.load_scene(1).expect_err("only one scene");
    assert!(
        matches!(&err, ZarrError::SceneIndex { path, index: 1, count: 1 } if path.ends_with("scenes")),
        "{err}"
    );
    assert!(matches!(
        ds.frames(200..249),
        Err(ZarrError::RangeOutOfBounds {
            start: 200,
            end: 249,
            len: 248,
            ..
        })
    ));
}

#[test]
fn invalid_string_in_a_record() {
    let (_tmp, dir) = write_tiny(Compression::Raw);
    // host starts at byte 16 of a scene record; 0x110000 is past the last code point.
    patch(&dir.join("scenes/0"), 16, &0x0011_0000u32.to_le_bytes());
    let err = read_err(&dir);
    assert!(
        matches!(&err, ZarrError::CorruptRecord { path, index: 0, field: "host", .. } if path.ends_with("scenes/0")),
        "{err}"
    );
}

#[test]
fn writer_rejects_invalid_contents_without_writing() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("out.zarr");

    let mut long_host = tiny_contents();
    long_host.scenes[1].host = "a-host-name-of-17".into();
    let err = write_dataset(&dir, &long_host, &WriteOptions::default()).expect_err("host");
    assert!(
        matches!(
            &err,
            ZarrError::InvalidContents {
                array: "scenes",
                index: 1,
                field: "host",
                ..
            }
        ),
        "{err}"
    );

    let mut long_face = tiny_contents();
    long_face.traffic_light_faces[4].face_id = "f".repeat(20);
    assert!(matches!(
        write_dataset(&dir, &long_face, &WriteOptions::default()),
        Err(ZarrError::InvalidContents {
            array: "traffic_light_faces",
            index: 4,
            field: "face_id",
            ..
        })
    ));

    let mut past = tiny_contents();
    past.frames[5].agent_index_interval[1] = 20;
    assert!(matches!(
        write_dataset(&dir, &past, &WriteOptions::default()),
        Err(ZarrError::BadInterval {
            index: 5,
            problem: IntervalProblem::OutOfRange { .. },
            ..
        })
    ));

    let mut gap = tiny_contents();
    gap.scenes[1].frame_index_interval = [4, 6];
    assert!(matches!(
        write_dataset(&dir, &gap, &WriteOptions::default()),
        Err(ZarrError::BadInterval {
            index: 1,
            field: "frame_index_interval",
            ..
        })
    ));

    let zero_chunks = WriteOptions {
        chunks: ChunkSizes {
            frames: 0,
            ..ChunkSizes::default()
        },
        ..WriteOptions::default()
    };
    assert!(matches!(
        write_dataset(&dir, &tiny_contents(), &zero_chunks),
        Err(ZarrError::InvalidContents {
            array: "frames",
            field: "chunks",
            ..
        })
    ));
    assert!(!dir.exists(), "nothing may be written for invalid contents");
}
