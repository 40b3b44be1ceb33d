//! Writing a set of exports: one file per pick and an index, all or nothing.
//!
//! The output is a folder: the scenario files, `index.json` (every file with its pick's
//! provenance) and, for ScenarioNet, the dataset's `dataset_summary.pkl` and
//! `dataset_mapping.pkl`, so the folder opens as a ScenarioNet dataset (MetaDrive's
//! `ScenarioEnv(data_directory=...)`). Everything is written to a temporary folder beside the
//! output and renamed into place, so a reader never sees half an export and a failed run
//! leaves nothing behind; an existing output is replaced only with `overwrite`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{ExportError, Exported, Format, Provenance, scenarionet, xosc};

/// One written file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExportFile {
    /// The file name inside the output folder.
    pub file: String,
    /// Entities in the scenario (the ego and every agent of the window).
    pub entities: usize,
    pub provenance: Provenance,
}

/// `index.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Index {
    pub format: Format,
    pub files: Vec<ExportFile>,
}

/// The name of the index file in an output folder.
pub const INDEX: &str = "index.json";

/// The file name of one export.
pub fn file_name(e: &Exported, format: Format) -> String {
    match format {
        Format::Xosc => format!("{}.xosc", e.provenance.id()),
        Format::Scenarionet => scenarionet::file_name(e),
    }
}

/// Fails when `out` exists and `overwrite` is not set: callers check this before any work.
pub fn check_output(out: &Path, overwrite: bool) -> Result<(), ExportError> {
    if !overwrite && std::fs::symlink_metadata(out).is_ok() {
        return Err(ExportError::Exists(out.to_path_buf()));
    }
    Ok(())
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ExportError + '_ {
    move |cause| ExportError::Io {
        path: path.to_path_buf(),
        cause,
    }
}

/// Writes `exports` in `format` to the folder `out` (see the module doc) and returns the index.
pub fn write_exports(
    out: &Path,
    format: Format,
    exports: &[Exported],
    overwrite: bool,
) -> Result<Index, ExportError> {
    check_output(out, overwrite)?;
    let mut files = Vec::with_capacity(exports.len());
    let mut contents: Vec<(String, Vec<u8>)> = Vec::with_capacity(exports.len() + 3);
    for e in exports {
        let name = file_name(e, format);
        if files.iter().any(|f: &ExportFile| f.file == name) {
            return Err(ExportError::Duplicate(name));
        }
        let bytes = match format {
            Format::Xosc => xosc::to_string(e)?.into_bytes(),
            Format::Scenarionet => scenarionet::to_bytes(e),
        };
        contents.push((name.clone(), bytes));
        files.push(ExportFile {
            file: name,
            entities: e.entities.len(),
            provenance: e.provenance.clone(),
        });
    }
    if format == Format::Scenarionet {
        let pickle = |r: Result<Vec<u8>, serde_pickle::Error>| {
            r.map_err(|err| ExportError::Encode {
                what: "the ScenarioNet index",
                message: err.to_string(),
            })
        };
        contents.push((
            "dataset_summary.pkl".into(),
            pickle(scenarionet::summary(exports))?,
        ));
        contents.push((
            "dataset_mapping.pkl".into(),
            pickle(scenarionet::mapping(exports))?,
        ));
    }
    let index = Index { format, files };
    let json = serde_json::to_vec_pretty(&index).map_err(|err| ExportError::Encode {
        what: INDEX,
        message: err.to_string(),
    })?;
    contents.push((INDEX.into(), json));

    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io(parent))?;
    let base = out
        .file_name()
        .map_or_else(|| "export".into(), |n| n.to_string_lossy().into_owned());
    let tmp = parent.join(format!(".{base}.partial-{}", std::process::id()));
    let result = (|| {
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir(&tmp).map_err(io(&tmp))?;
        for (name, bytes) in &contents {
            let path = tmp.join(name);
            std::fs::write(&path, bytes).map_err(io(&path))?;
        }
        replace(&tmp, out, overwrite)
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result.map(|()| index)
}

/// Renames the finished folder `tmp` to `out`, moving an existing `out` aside first and
/// removing it once the new one is in place.
fn replace(tmp: &Path, out: &Path, overwrite: bool) -> Result<(), ExportError> {
    let old: Option<PathBuf> = if overwrite && std::fs::symlink_metadata(out).is_ok() {
        let mut aside = tmp.as_os_str().to_owned();
        aside.push(".old");
        let aside = PathBuf::from(aside);
        std::fs::rename(out, &aside).map_err(io(out))?;
        Some(aside)
    } else {
        None
    };
    drfsearch_sim::files::persist(tmp, out).map_err(io(out))?;
    if let Some(old) = old {
        let gone = if old.is_dir() {
            std::fs::remove_dir_all(&old)
        } else {
            std::fs::remove_file(&old)
        };
        gone.map_err(io(&old))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EgoTrajectory;
    use crate::testing::exported;

    #[test]
    fn an_existing_output_is_kept_without_overwrite_and_replaced_with_it() {
        let dir = tempfile::tempdir().expect("tmp");
        let out = dir.path().join("picks");
        let e = exported(EgoTrajectory::Logged);
        let index =
            write_exports(&out, Format::Xosc, std::slice::from_ref(&e), false).expect("write");
        assert_eq!(index.files.len(), 1);
        let xosc = out.join(&index.files[0].file);
        assert!(xosc.is_file());
        let read: Index =
            serde_json::from_slice(&std::fs::read(out.join(INDEX)).expect("index")).expect("json");
        assert_eq!(read, index);

        let err = write_exports(&out, Format::Scenarionet, std::slice::from_ref(&e), false)
            .expect_err("exists");
        assert_eq!(
            err.to_string(),
            format!("{}: exists (pass --overwrite to replace it)", out.display())
        );
        assert!(xosc.is_file(), "the old export is untouched");

        write_exports(&out, Format::Scenarionet, std::slice::from_ref(&e), true).expect("replace");
        assert!(!xosc.exists(), "the old export is gone");
        for f in ["dataset_summary.pkl", "dataset_mapping.pkl", INDEX] {
            assert!(out.join(f).is_file(), "{f}");
        }
        // No temporary folder is left beside the output.
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .expect("ls")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(left, vec![std::ffi::OsString::from("picks")]);
    }
}
