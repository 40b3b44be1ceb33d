//! Properties of the worker's decoding of untrusted bytes, shared by the cargo-fuzz targets
//! `checkpoint_manifest` and `wire_convert` (`fuzz/`, nightly) and the bounded proptest tests
//! of this crate (`tests/fuzz_props.rs`), so both check the same thing:
//!
//! - [`manifest`]: a checkpoint's `manifest.json` (what `drfsearch publish` reads and every
//!   worker downloads with a policy): parsing and the checks made before any weights are read
//!   never panic, and a parsed manifest written back parses to the same value;
//! - [`policy_load`]: a manifest and weights file loaded as a worker loads a downloaded policy
//!   ([`IlPolicy::load`]), the manifest's hash set to the weights' so the loader gets past it;
//! - [`lease`]: a `ShardLease` decoded into a shard task.
//!
//! Not a public API: hidden from the docs, only for `fuzz/` and tests.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use drfsearch_proto::v1 as pb;
use prost::Message;

use crate::policy::checkpoint::{
    MANIFEST_FILE, WEIGHTS_FILE, check_manifest, parse_manifest, sha256_hex,
};
use crate::policy::{IlPolicy, InferenceOptions};
use crate::service::task::ShardTask;

/// `manifest.json` parsing and checking; a parsed manifest round-trips through its JSON.
pub fn manifest(data: &[u8]) {
    let path = Path::new("checkpoint").join(MANIFEST_FILE);
    match parse_manifest(&path, data) {
        Ok(m) => {
            let text = serde_json::to_vec_pretty(&m).expect("a parsed manifest serialises");
            let again = parse_manifest(&path, &text).expect("a written manifest parses");
            assert_eq!(again, m, "manifest round trip");
            match check_manifest(&path, &m, None) {
                Ok(()) => {
                    assert_eq!(m.parameters, m.model.num_parameters());
                }
                Err(e) => {
                    let _ = e.to_string();
                }
            }
            let _ = check_manifest(&path, &m, Some(&m.model));
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(
                msg.contains(MANIFEST_FILE),
                "error does not name the file: {msg}"
            );
        }
    }
}

/// A scratch folder per call (unique in the process), removed when dropped.
struct Scratch(PathBuf);

impl Scratch {
    fn new() -> std::io::Result<Self> {
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("drfsearch-fuzz-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        Ok(Self(dir))
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// `data` is a manifest, a NUL byte and a weights file: [`manifest`] on the manifest, then
/// (when it is a JSON object) the pair written as a checkpoint folder with `weights_sha256`
/// set to the weights' hash and loaded with [`IlPolicy::load`], which must not panic.
pub fn policy_load(data: &[u8]) {
    let (text, weights) = match data.iter().position(|b| *b == 0) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, &[][..]),
    };
    manifest(text);
    let Ok(serde_json::Value::Object(mut json)) = serde_json::from_slice(text) else {
        return;
    };
    json.insert("weights_sha256".into(), sha256_hex(weights).into());
    let Ok(patched) = serde_json::to_vec(&json) else {
        return;
    };
    let Ok(dir) = Scratch::new() else {
        return;
    };
    if std::fs::write(dir.0.join(MANIFEST_FILE), &patched).is_err()
        || std::fs::write(dir.0.join(WEIGHTS_FILE), weights).is_err()
    {
        return;
    }
    match IlPolicy::load(&dir.0, &InferenceOptions::default()) {
        Ok(p) => assert!(
            p.manifest().is_some(),
            "a loaded checkpoint keeps its manifest"
        ),
        Err(e) => {
            let _ = e.to_string();
        }
    }
}

/// A `ShardLease` decoded into a shard task: a task or an error naming the field.
pub fn lease(data: &[u8]) {
    let Ok(l) = pb::ShardLease::decode(data) else {
        return;
    };
    match ShardTask::from_lease(&l, 4) {
        Ok(t) => assert_eq!(t.agents.len(), l.agent_track_ids.len()),
        Err(e) => {
            let _ = e.to_string();
        }
    }
}
