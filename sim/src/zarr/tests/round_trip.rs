//! Writing what was read gives back exactly the same contents, with every compression, and the
//! writer's metadata matches the real dataset's byte for byte.

use std::path::Path;

use crate::testdata::require_lyft_sample;
use crate::zarr::{
    ChunkSizes, Compression, DatasetContents, WriteOptions, ZarrDataset, ZarrError, write_dataset,
};

fn sample_contents() -> DatasetContents {
    ZarrDataset::open(require_lyft_sample())
        .expect("open")
        .read_all()
        .expect("read_all")
}

fn write_read(contents: &DatasetContents, dir: &Path, options: &WriteOptions) -> DatasetContents {
    write_dataset(dir, contents, options).expect("write");
    ZarrDataset::open(dir)
        .expect("reopen")
        .read_all()
        .expect("read back")
}

#[test]
fn sample_round_trips_raw_and_blosc() {
    let contents = sample_contents();
    assert_eq!(contents.agents.len(), 20_802);
    for compression in [
        Compression::Raw,
        Compression::BloscLz4 { shuffle: true },
        Compression::BloscLz4 { shuffle: false },
    ] {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path().join("copy.zarr");
        let options = WriteOptions {
            compression,
            ..WriteOptions::default()
        };
        let back = write_read(&contents, &dir, &options);
        assert!(
            back == contents,
            "{compression:?}: contents differ after the round trip"
        );
        let agents0 = std::fs::metadata(dir.join("agents/0"))
            .expect("chunk")
            .len();
        match compression {
            Compression::Raw => assert_eq!(agents0, 20_000 * 116),
            Compression::BloscLz4 { .. } => assert!(agents0 < 20_000 * 116 / 2, "{agents0}"),
        }
    }
}

#[test]
fn written_metadata_is_identical_to_the_sample() {
    let sample = require_lyft_sample();
    let contents = sample_contents();
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("copy.zarr");
    write_dataset(&dir, &contents, &WriteOptions::default()).expect("write");
    for file in [
        ".zgroup",
        ".zattrs",
        "scenes/.zarray",
        "frames/.zarray",
        "agents/.zarray",
        "traffic_light_faces/.zarray",
    ] {
        let want = std::fs::read_to_string(sample.join(file)).expect("sample file");
        let got = std::fs::read_to_string(dir.join(file)).expect("written file");
        assert_eq!(got, want, "{file}");
    }
}

#[test]
fn small_chunks_round_trip_and_load_the_same_scene() {
    let sample = ZarrDataset::open(require_lyft_sample()).expect("open");
    let contents = sample.read_all().expect("read_all");
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("small.zarr");
    let options = WriteOptions {
        chunks: ChunkSizes {
            scenes: 1,
            frames: 17,
            agents: 1_000,
            traffic_light_faces: 333,
        },
        ..WriteOptions::default()
    };
    let back = write_read(&contents, &dir, &options);
    assert!(back == contents);
    let ds = ZarrDataset::open(&dir).expect("open");
    assert_eq!(ds.agents_array().num_chunks(), 21);
    assert_eq!(ds.frames_array().num_chunks(), 15);
    assert_eq!(
        ds.load_scene(0).expect("scene"),
        sample.load_scene(0).expect("scene")
    );
    // A range inside one chunk only needs that chunk: removing another chunk does not matter.
    std::fs::remove_file(dir.join("agents/20")).expect("remove");
    let ds = ZarrDataset::open(&dir).expect("open");
    assert_eq!(
        ds.agents(1_000..2_000).expect("chunk 1"),
        contents.agents[1_000..2_000]
    );
    assert!(matches!(
        ds.agents(19_999..20_001),
        Err(ZarrError::Missing { path, .. }) if path.ends_with("agents/20")
    ));
}

#[test]
fn empty_dataset_round_trips() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("empty.zarr");
    let back = write_read(&DatasetContents::default(), &dir, &WriteOptions::default());
    assert_eq!(back, DatasetContents::default());
    let ds = ZarrDataset::open(&dir).expect("open");
    assert_eq!(ds.num_scenes(), 0);
    assert!(matches!(
        ds.load_scene(0),
        Err(ZarrError::SceneIndex {
            index: 0,
            count: 0,
            ..
        })
    ));
}

#[test]
fn non_empty_target_needs_overwrite() {
    let contents = sample_contents();
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("out.zarr");
    std::fs::create_dir_all(&dir).expect("mkdir");
    std::fs::write(dir.join("notes.txt"), "keep me").expect("write");
    let err = write_dataset(&dir, &contents, &WriteOptions::default()).expect_err("not empty");
    assert!(
        matches!(&err, ZarrError::NotEmpty { path } if path == &dir),
        "{err}"
    );
    assert!(!dir.join(".zgroup").exists(), "nothing written on error");

    // Overwrite replaces a previous, larger dataset's arrays completely.
    let small_chunks = WriteOptions {
        chunks: ChunkSizes {
            agents: 100,
            ..ChunkSizes::default()
        },
        overwrite: true,
        ..WriteOptions::default()
    };
    write_dataset(&dir, &contents, &small_chunks).expect("first write");
    assert!(dir.join("agents/200").exists());
    let overwrite = WriteOptions {
        overwrite: true,
        ..WriteOptions::default()
    };
    let back = write_read(&contents, &dir, &overwrite);
    assert!(back == contents);
    assert!(!dir.join("agents/200").exists(), "stale chunks are removed");
    assert!(
        dir.join("notes.txt").exists(),
        "foreign files are left alone"
    );
}
