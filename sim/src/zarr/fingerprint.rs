//! A dataset's fingerprint: which dataset a pick, a checkpoint or an export came from.
//!
//! SHA-256 over the metadata files (`.zgroup`, `.zattrs`, every array's `.zarray`) and the
//! scenes array's chunks, which index every frame. Cheap even for the full dataset (it reads
//! no frame or agent chunk), and it changes whenever the scenes change. Training manifests
//! record it for their datasets, `drfsearch critical` for its picks, and `drfsearch export`
//! refuses a dataset whose fingerprint is not the picks'.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::error::ZarrError;

/// The fingerprint of the zarr dataset folder `path`, as lowercase hex.
pub fn fingerprint(path: &Path) -> Result<String, ZarrError> {
    let mut h = Sha256::new();
    let mut files: Vec<PathBuf> = vec![path.join(".zgroup"), path.join(".zattrs")];
    for array in ["scenes", "frames", "agents", "traffic_light_faces"] {
        files.push(path.join(array).join(".zarray"));
    }
    let scenes_dir = path.join("scenes");
    let mut chunks: Vec<PathBuf> = std::fs::read_dir(&scenes_dir)
        .map_err(|e| ZarrError::io(&scenes_dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| !n.to_string_lossy().starts_with('.'))
        })
        .collect();
    chunks.sort();
    files.extend(chunks);
    for f in files {
        if let Ok(bytes) = std::fs::read(&f) {
            let rel = f.strip_prefix(path).unwrap_or(&f);
            h.update(rel.to_string_lossy().as_bytes());
            h.update((bytes.len() as u64).to_le_bytes());
            h.update(&bytes);
        }
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}
