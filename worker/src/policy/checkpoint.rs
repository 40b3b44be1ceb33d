//! Policy checkpoints: a folder with `weights.safetensors`, an optional
//! `optimizer.safetensors` (AdamW moments, for exact resume) and `manifest.json`, which records
//! the architecture, head, normalisation constants, training configuration, dataset
//! fingerprints, parent version, the augmented demonstrations mixed in (if any) and the
//! SHA-256 of every binary file.
//!
//! Loading checks the manifest's format version, both hashes, the normalisation constants
//! against this build's, an optional expected architecture, and that the weights are exactly
//! the tensors the architecture needs; any mismatch is an error that says which.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::policy::error::Error;
use crate::policy::features::{EGO_NORM, OTHER_NORM};
use crate::policy::model::ModelConfig;
use crate::policy::train::{AugmentationMode, TrainConfig};

/// Version of the manifest layout.
pub const MANIFEST_VERSION: u32 = 1;
pub const MANIFEST_FILE: &str = "manifest.json";
pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// The feature normalisation the weights were trained with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    pub ego: [f64; 3],
    pub other: [f64; 3],
}

impl Normalisation {
    /// The constants this build's feature code uses.
    pub fn current() -> Self {
        Self {
            ego: EGO_NORM,
            other: OTHER_NORM,
        }
    }
}

/// Identifies a training dataset without storing it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetFingerprint {
    /// A human-readable name (the path it was read from, or `memory`).
    pub name: String,
    /// SHA-256 over the dataset's metadata and scene index (see [`fingerprint_zarr`]).
    pub sha256: String,
    pub scenes: usize,
}

/// The augmented data a run mixed into its batches: `drfsearch augment`'s demonstrations, or
/// the critical windows it fine-tuned in (DAgger).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AugmentationInfo {
    /// The demonstrations' datasets, or the datasets the critical windows were cut from.
    pub datasets: Vec<DatasetFingerprint>,
    /// The desired DRF behaviour that produced the demonstrations, from the datasets'
    /// `.zattrs` (several different ones are joined by `,`), or the DAgger expert's.
    pub behaviour: Option<String>,
    /// Share of every batch drawn from them (`TrainConfig::augmented_fraction`), after the ramp.
    pub fraction: f64,
    /// Replayed demonstrations or DAgger (absent in manifests from before DAgger existed).
    #[serde(default)]
    pub mode: AugmentationMode,
    /// Iterations over which the share rose from none to `fraction` (0: no ramp).
    #[serde(default)]
    pub ramp: u64,
    /// DAgger: which critical windows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critical: Option<CriticalInfo>,
}

/// The critical windows of a DAgger run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CriticalInfo {
    pub windows: usize,
    /// `CriticalData::fingerprint`: the windows, their DRF agents and parameters, the expert.
    pub sha256: String,
    /// The expert was queried every this many steps.
    pub query_every: usize,
}

/// The key of a dataset's `.zattrs` under which `drfsearch augment` describes the augmentation.
pub const AUGMENTATION_ATTR: &str = "drfsearch_augmentation";

/// What `manifest.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    /// This checkpoint's version: the first 16 hex digits of the weights' SHA-256.
    pub version: String,
    /// The version this one was trained from, if any.
    pub parent: Option<String>,
    /// The coordinator's training round that produced it, if any (`drfsearch trainer`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub round: Option<String>,
    pub model: ModelConfig,
    pub normalisation: Normalisation,
    /// Absent for checkpoints not produced by the trainer.
    pub training: Option<TrainConfig>,
    /// Training iterations done so far.
    pub iteration: u64,
    pub datasets: Vec<DatasetFingerprint>,
    /// Augmented demonstrations mixed into training; absent in manifests from before.
    #[serde(default)]
    pub augmentation: Option<AugmentationInfo>,
    pub parameters: usize,
    pub weights_sha256: String,
    /// Present when the optimizer state was saved (exact resume).
    pub optimizer_sha256: Option<String>,
}

/// What [`save`] is given besides the tensors.
#[derive(Debug, Clone)]
pub struct SaveInfo<'a> {
    pub model: &'a ModelConfig,
    pub training: Option<&'a TrainConfig>,
    pub iteration: u64,
    pub datasets: &'a [DatasetFingerprint],
    pub parent: Option<&'a str>,
    pub round: Option<&'a str>,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    drfsearch_sim::files::write_atomic(path, bytes).map_err(|e| Error::io(path, e))
}

fn serialize(tensors: &BTreeMap<String, Tensor>) -> Result<Vec<u8>, Error> {
    let views: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    safetensors::serialize(views, None).map_err(|e| Error::Candle(candle_core::Error::wrap(e)))
}

/// Writes a checkpoint into `dir` (created if needed); the manifest is written last, so a
/// folder with a manifest is complete.
pub fn save(
    dir: &Path,
    weights: &BTreeMap<String, Tensor>,
    optimizer: Option<&BTreeMap<String, Tensor>>,
    info: &SaveInfo<'_>,
) -> Result<Manifest, Error> {
    save_with_augmentation(dir, weights, optimizer, info, None)
}

/// [`save`], recording the augmented demonstrations the weights were trained on.
pub fn save_with_augmentation(
    dir: &Path,
    weights: &BTreeMap<String, Tensor>,
    optimizer: Option<&BTreeMap<String, Tensor>>,
    info: &SaveInfo<'_>,
    augmentation: Option<&AugmentationInfo>,
) -> Result<Manifest, Error> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let bytes = serialize(weights)?;
    let weights_sha256 = sha256_hex(&bytes);
    write_atomic(&dir.join(WEIGHTS_FILE), &bytes)?;
    let optimizer_sha256 = match optimizer {
        Some(o) => {
            let bytes = serialize(o)?;
            write_atomic(&dir.join(OPTIMIZER_FILE), &bytes)?;
            Some(sha256_hex(&bytes))
        }
        None => None,
    };
    let manifest = Manifest {
        format_version: MANIFEST_VERSION,
        version: weights_sha256[..16].to_string(),
        parent: info.parent.map(str::to_string),
        round: info.round.map(str::to_string),
        model: *info.model,
        normalisation: Normalisation::current(),
        training: info.training.cloned(),
        iteration: info.iteration,
        datasets: info.datasets.to_vec(),
        augmentation: augmentation.cloned(),
        parameters: weights.values().map(|t| t.elem_count()).sum(),
        weights_sha256,
        optimizer_sha256,
    };
    let path = dir.join(MANIFEST_FILE);
    let json = serde_json::to_vec_pretty(&manifest).map_err(|source| Error::Manifest {
        path: path.clone(),
        cause: source,
    })?;
    write_atomic(&path, &json)?;
    Ok(manifest)
}

/// A verified checkpoint in memory.
#[derive(Debug)]
pub struct Loaded {
    pub manifest: Manifest,
    pub weights: HashMap<String, Tensor>,
    /// The AdamW moments, when saved.
    pub optimizer: Option<HashMap<String, Tensor>>,
}

/// Reads the manifest of `dir` (no verification beyond parsing).
pub fn read_manifest(dir: &Path) -> Result<Manifest, Error> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    parse_manifest(&path, &bytes)
}

/// Parses the text of the manifest read from `path` (named in errors) and checks its format
/// version.
pub fn parse_manifest(path: &Path, bytes: &[u8]) -> Result<Manifest, Error> {
    let manifest: Manifest = serde_json::from_slice(bytes).map_err(|source| Error::Manifest {
        path: path.to_path_buf(),
        cause: source,
    })?;
    if manifest.format_version != MANIFEST_VERSION {
        return Err(Error::ManifestVersion {
            path: path.to_path_buf(),
            found: manifest.format_version,
            expected: MANIFEST_VERSION,
        });
    }
    Ok(manifest)
}

/// Checks a parsed manifest (read from `path`, named in errors) before any weights are read:
/// the architecture (equal to `expected` when given, and valid), the normalisation constants
/// against this build's, and the parameter count against the architecture's.
pub fn check_manifest(
    path: &Path,
    manifest: &Manifest,
    expected: Option<&ModelConfig>,
) -> Result<(), Error> {
    let mismatch = |reason: String| Error::Mismatch {
        path: path.to_path_buf(),
        reason,
    };
    if let Some(exp) = expected
        && exp != &manifest.model
    {
        return Err(mismatch(format!(
            "architecture {:?} was expected, the manifest has {:?}",
            exp, manifest.model
        )));
    }
    manifest.model.validate()?;
    if manifest.normalisation != Normalisation::current() {
        return Err(mismatch(format!(
            "normalisation {:?} differs from this build's {:?}",
            manifest.normalisation,
            Normalisation::current()
        )));
    }
    if manifest.parameters != manifest.model.num_parameters() {
        return Err(mismatch(format!(
            "{} parameters recorded, the architecture has {}",
            manifest.parameters,
            manifest.model.num_parameters()
        )));
    }
    Ok(())
}

fn read_verified(path: PathBuf, expected: &str) -> Result<Vec<u8>, Error> {
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let actual = sha256_hex(&bytes);
    if actual != expected {
        return Err(Error::HashMismatch {
            path,
            expected: expected.to_string(),
            actual,
        });
    }
    Ok(bytes)
}

/// Loads and verifies the checkpoint in `dir`, optimizer moments included (what an exact
/// resume needs); `expected`, when given, must equal the manifest's architecture.
pub fn load(dir: &Path, expected: Option<&ModelConfig>, device: &Device) -> Result<Loaded, Error> {
    load_parts(dir, expected, device, true)
}

/// Loads and verifies the manifest and the weights only: what inference and fine-tuning (which
/// starts a new optimizer) need. `optimizer.safetensors` is neither read nor required, so a
/// frozen policy published without it loads, and an urban-driver checkpoint reads a third of
/// the bytes.
pub fn load_weights(
    dir: &Path,
    expected: Option<&ModelConfig>,
    device: &Device,
) -> Result<Loaded, Error> {
    load_parts(dir, expected, device, false)
}

fn load_parts(
    dir: &Path,
    expected: Option<&ModelConfig>,
    device: &Device,
    with_optimizer: bool,
) -> Result<Loaded, Error> {
    let manifest = read_manifest(dir)?;
    check_manifest(&dir.join(MANIFEST_FILE), &manifest, expected)?;
    let wpath = dir.join(WEIGHTS_FILE);
    let bytes = read_verified(wpath.clone(), &manifest.weights_sha256)?;
    let weights =
        candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| Error::Weights {
            path: wpath.clone(),
            reason: e.to_string(),
        })?;
    let total: usize = weights.values().map(|t| t.elem_count()).sum();
    if total != manifest.parameters {
        return Err(Error::Weights {
            path: wpath,
            reason: format!(
                "{} values stored, the architecture has {} parameters",
                total, manifest.parameters
            ),
        });
    }
    let optimizer = match manifest
        .optimizer_sha256
        .as_ref()
        .filter(|_| with_optimizer)
    {
        Some(h) => {
            let opath = dir.join(OPTIMIZER_FILE);
            let bytes = read_verified(opath.clone(), h)?;
            Some(
                candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| {
                    Error::Weights {
                        path: opath,
                        reason: e.to_string(),
                    }
                })?,
            )
        }
        None => None,
    };
    Ok(Loaded {
        manifest,
        weights,
        optimizer,
    })
}

/// A fingerprint of a zarr dataset folder ([`drfsearch_sim::zarr::fingerprint()`]: SHA-256 over
/// its metadata files and the scenes array's chunks, which index every frame).
pub fn fingerprint_zarr(path: &Path, scenes: usize) -> Result<DatasetFingerprint, Error> {
    Ok(DatasetFingerprint {
        name: path.display().to_string(),
        sha256: drfsearch_sim::zarr::fingerprint(path).map_err(|e| match e {
            drfsearch_sim::zarr::ZarrError::Io { path, cause } => Error::Io { path, cause },
            other => Error::io(path, std::io::Error::other(other.to_string())),
        })?,
        scenes,
    })
}

/// A fingerprint of scenes held in memory (synthetic data): SHA-256 of their JSON.
pub fn fingerprint_scenes(scenes: &[drfsearch_sim::scene::Scene]) -> DatasetFingerprint {
    let mut h = Sha256::new();
    for s in scenes {
        if let Ok(j) = serde_json::to_vec(s) {
            h.update(&j);
        }
    }
    let digest = h.finalize();
    DatasetFingerprint {
        name: "memory".to_string(),
        sha256: digest.iter().map(|b| format!("{b:02x}")).collect(),
        scenes: scenes.len(),
    }
}

/// The behaviour name `drfsearch augment` recorded in the zarr dataset at `path`:
/// `.zattrs` -> `drfsearch_augmentation` -> `behaviour` -> `name`. `None` when the dataset has
/// no `.zattrs` or it does not say; an error when `path` is not a folder or `.zattrs` is not
/// JSON.
pub fn augmentation_behaviour(path: &Path) -> Result<Option<String>, Error> {
    if !path.is_dir() {
        return Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no dataset folder here"),
        ));
    }
    let attrs = path.join(".zattrs");
    let bytes = match std::fs::read(&attrs) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(&attrs, e)),
    };
    let json: serde_json::Value = serde_json::from_slice(&bytes).map_err(|e| {
        Error::io(
            &attrs,
            std::io::Error::new(std::io::ErrorKind::InvalidData, format!("not JSON: {e}")),
        )
    })?;
    Ok(json
        .get(AUGMENTATION_ATTR)
        .and_then(|a| a.get("behaviour"))
        .and_then(|b| b.get("name"))
        .and_then(|n| n.as_str())
        .map(str::to_string))
}

/// The behaviour of several augmented datasets ([`augmentation_behaviour`]): the distinct names
/// in the order first seen, joined by `,`; `None` when none says.
pub fn augmentation_behaviours(paths: &[impl AsRef<Path>]) -> Result<Option<String>, Error> {
    let mut names: Vec<String> = Vec::new();
    for p in paths {
        if let Some(n) = augmentation_behaviour(p.as_ref())?
            && !names.contains(&n)
        {
            names.push(n);
        }
    }
    Ok((!names.is_empty()).then(|| names.join(",")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dataset_with_attrs(root: &Path, name: &str, attrs: Option<&str>) -> PathBuf {
        let p = root.join(name);
        std::fs::create_dir_all(&p).expect("mkdir");
        if let Some(a) = attrs {
            std::fs::write(p.join(".zattrs"), a).expect("write .zattrs");
        }
        p
    }

    #[test]
    fn augmentation_behaviour_reads_zattrs_and_joins_distinct_names() {
        let tmp = tempfile::tempdir().expect("tmp");
        let attrs = |name: &str| {
            format!(
                r#"{{"{AUGMENTATION_ATTR}": {{"behaviour": {{"name": "{name}", "gain": 0.025}}}}}}"#
            )
        };
        let a = dataset_with_attrs(tmp.path(), "a.zarr", Some(&attrs("assertive-rear")));
        let b = dataset_with_attrs(tmp.path(), "b.zarr", Some(&attrs("cautious")));
        let c = dataset_with_attrs(tmp.path(), "c.zarr", Some(&attrs("assertive-rear")));
        let plain = dataset_with_attrs(tmp.path(), "plain.zarr", Some("{}"));
        let bare = dataset_with_attrs(tmp.path(), "bare.zarr", None);
        assert_eq!(
            augmentation_behaviour(&a).expect("a").as_deref(),
            Some("assertive-rear")
        );
        assert_eq!(augmentation_behaviour(&plain).expect("plain"), None);
        assert_eq!(augmentation_behaviour(&bare).expect("bare"), None);
        assert_eq!(
            augmentation_behaviours(&[&a, &plain, &b, &c])
                .expect("joined")
                .as_deref(),
            Some("assertive-rear,cautious")
        );
        assert_eq!(
            augmentation_behaviours(&[&plain, &bare]).expect("none"),
            None
        );

        let missing = tmp.path().join("missing.zarr");
        let err = augmentation_behaviour(&missing).expect_err("missing dataset");
        assert!(err.to_string().contains("missing.zarr"), "{err}");
        let broken = dataset_with_attrs(tmp.path(), "broken.zarr", Some("{not json"));
        let err = augmentation_behaviour(&broken).expect_err("broken .zattrs");
        assert!(err.to_string().contains(".zattrs"), "{err}");
    }

    #[test]
    fn manifests_without_augmentation_still_parse() {
        let tmp = tempfile::tempdir().expect("tmp");
        let cfg = crate::policy::ModelConfig::preset(
            crate::policy::Preset::Small,
            crate::policy::HeadKind::Spline,
        );
        let info = SaveInfo {
            model: &cfg,
            training: Some(&TrainConfig::default()),
            iteration: 0,
            datasets: &[],
            parent: None,
            round: None,
        };
        let saved = save(tmp.path(), &BTreeMap::new(), None, &info).expect("save");
        assert_eq!(saved.augmentation, None);
        // A manifest as written before augmentation existed: neither key present.
        let path = tmp.path().join(MANIFEST_FILE);
        let mut json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).expect("read")).expect("json");
        let obj = json.as_object_mut().expect("object");
        obj.remove("augmentation");
        obj["training"]
            .as_object_mut()
            .expect("training")
            .remove("augmented_fraction");
        std::fs::write(&path, serde_json::to_vec(&json).expect("ser")).expect("write");
        let old = read_manifest(tmp.path()).expect("old manifest parses");
        assert_eq!(old.augmentation, None);
        assert_eq!(old.training.map(|t| t.augmented_fraction), Some(0.0));
    }
}
