//! Writing a file so that no reader, and no crash, ever sees half of it: the one helper every
//! crate of the project writes its files with (checkpoints, the policy cache, renderings,
//! critical picks, backups, the cycle's outputs).
//!
//! [`write_atomic`] writes the bytes to a temporary file in the target's folder under a
//! unique name (`tempfile`: two processes writing the same path never share a temporary
//! file), syncs it, renames it over the target and syncs the folder, so after a power cut the
//! path holds the old content or the new one, whole. [`persist`] does the last two steps for a
//! file or folder made some other way (SQLite's `VACUUM INTO`, a dataset folder).

use std::io::Write;
use std::path::Path;

/// The folder `path` lives in (`.` for a bare file name).
fn folder(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// Writes `bytes` to `path` atomically and durably (see the module doc).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let name = path.file_name().ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{} names no file", path.display()),
        )
    })?;
    let mut prefix = std::ffi::OsString::from(".");
    prefix.push(name);
    prefix.push(".");
    let dir = folder(path);
    let mut tmp = tempfile::Builder::new()
        .prefix(&prefix)
        .suffix(".tmp")
        .tempfile_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    sync_folder(dir)
}

/// Syncs `tmp` (a finished file, or a folder whose files are written), renames it to `path`
/// (which must not be a non-empty folder) and syncs the folder that holds them.
pub fn persist(tmp: &Path, path: &Path) -> std::io::Result<()> {
    std::fs::File::open(tmp)?.sync_all()?;
    std::fs::rename(tmp, path)?;
    sync_folder(folder(path))
}

/// Makes a rename or a new entry in `dir` durable (a no-op where folders cannot be opened).
fn sync_folder(dir: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    std::fs::File::open(dir)?.sync_all()?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_write_replaces_the_file_whole_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("out.json");
        write_atomic(&path, b"first").expect("write");
        write_atomic(&path, b"second, longer").expect("rewrite");
        assert_eq!(std::fs::read(&path).expect("read"), b"second, longer");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("list")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("out.json")]);
    }

    /// Two writers of one path (two workers sharing a policy cache) each write their own
    /// temporary file: the path ends with one writer's bytes, never a mix.
    #[test]
    fn concurrent_writers_of_one_path_never_mix() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("weights.bin");
        let a = vec![b'a'; 1 << 20];
        let b = vec![b'b'; 1 << 20];
        std::thread::scope(|s| {
            for bytes in [&a, &b] {
                let path = &path;
                s.spawn(move || {
                    for _ in 0..20 {
                        write_atomic(path, bytes).expect("write");
                    }
                });
            }
        });
        let got = std::fs::read(&path).expect("read");
        assert!(got == a || got == b, "mixed contents");
    }

    #[test]
    fn a_path_without_a_file_name_is_an_error() {
        assert!(write_atomic(Path::new("/"), b"x").is_err());
    }
}
