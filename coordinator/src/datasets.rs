//! Dataset roots: the only directories whose datasets a SubmitBatch dataset reference may name.
//!
//! A reference is read by the coordinator, with the coordinator's permissions, so without roots
//! any client could make it open any path on its filesystem and learn from the answer whether
//! that path exists. A reference is resolved only under the configured roots: one that starts
//! with a root (as configured or canonical) names the rest below it, any other relative one is
//! tried against each root in turn, and any other absolute one is refused. `..` is refused
//! wherever it appears past the root's own path, before the filesystem is asked anything, so
//! the answer never depends on what exists outside a root.
//!
//! Each root is opened once, when the coordinator opens, as a directory handle. A dataset is
//! opened below that handle and every one of its files below the dataset's own handle, with
//! `openat2(RESOLVE_BENEATH | RESOLVE_NO_MAGICLINKS)` on Linux: the kernel resolves the path
//! and refuses any step out of the directory (`..`, an absolute or escaping symlink), at the
//! moment of each open. A directory swapped for a symlink while a dataset is read is refused
//! the same way, never followed out. Symlinks that stay inside are followed.
//!
//! A reference outside every root is refused with one message whatever the path. Only inside
//! the roots may the answer say that a dataset is missing. Errors reaching clients name files by
//! the client's own reference, never by the server's paths.

use std::fs::File;
use std::io;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use drfsearch_sim::zarr::Files;

/// A configured root: the path as given, its canonical form and its directory handle.
#[derive(Debug, Clone)]
pub struct DatasetRoot {
    pub given: PathBuf,
    pub canonical: PathBuf,
    dir: Arc<File>,
}

impl PartialEq for DatasetRoot {
    fn eq(&self, other: &Self) -> bool {
        self.given == other.given && self.canonical == other.canonical
    }
}

impl DatasetRoot {
    /// Canonicalises `given` and opens it (it must exist and be a directory).
    pub fn new(given: &Path) -> io::Result<DatasetRoot> {
        let canonical = given.canonicalize()?;
        if !canonical.is_dir() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "not a directory",
            ));
        }
        let dir = File::open(&canonical)?;
        Ok(DatasetRoot {
            given: given.to_path_buf(),
            canonical,
            dir: Arc::new(dir),
        })
    }
}

/// Why a reference was not resolved.
#[derive(Debug)]
pub enum Refusal {
    /// Outside every root (or not provably inside): PermissionDenied, saying nothing more.
    Outside,
    /// Inside a root, but no dataset is there.
    Missing,
}

/// A dataset found under a root: the path it is stored under and the reader of its files,
/// confined below its directory.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The root's canonical path joined with the reference's path below it.
    pub path: PathBuf,
    pub files: Arc<dyn Files>,
}

/// Whether every component of `p` is a plain name (or a leading `/`): no `..`, no `.`.
fn plain(p: &Path) -> bool {
    p.components().enumerate().all(|(i, c)| match c {
        Component::Normal(_) => true,
        Component::RootDir => i == 0,
        Component::CurDir | Component::ParentDir | Component::Prefix(_) => false,
    })
}

/// Resolves `reference` under `roots` to the dataset to read.
pub fn resolve(roots: &[DatasetRoot], reference: &str) -> Result<Resolved, Refusal> {
    let p = Path::new(reference);
    // A reference that starts with a root as configured (the operator's path, `..` and all)
    // or as canonical names the rest of it below that root; the rest must be plain.
    for r in roots {
        for base in [&r.canonical, &r.given] {
            if let Ok(rest) = p.strip_prefix(base) {
                if !plain(rest) || rest.is_absolute() {
                    return Err(Refusal::Outside);
                }
                return open_below(r, rest);
            }
        }
    }
    if p.is_absolute() || !plain(p) {
        return Err(Refusal::Outside);
    }
    let mut missing = false;
    for r in roots {
        match open_below(r, p) {
            Ok(d) => return Ok(d),
            Err(Refusal::Outside) => return Err(Refusal::Outside),
            Err(Refusal::Missing) => missing = true,
        }
    }
    Err(if missing {
        Refusal::Missing
    } else {
        Refusal::Outside
    })
}

/// The dataset folder `rest` below `root` (plain components only).
fn open_below(root: &DatasetRoot, rest: &Path) -> Result<Resolved, Refusal> {
    let rel = if rest.as_os_str().is_empty() {
        Path::new(".")
    } else {
        rest
    };
    let dir = beneath::open_dir(&root.dir, rel).map_err(|e| match e.kind() {
        io::ErrorKind::NotFound | io::ErrorKind::NotADirectory => Refusal::Missing,
        _ => Refusal::Outside,
    })?;
    Ok(Resolved {
        path: if rest.as_os_str().is_empty() {
            root.canonical.clone()
        } else {
            root.canonical.join(rest)
        },
        files: Arc::new(Beneath(dir)),
    })
}

/// A dataset's files, each opened below its directory handle.
#[derive(Debug)]
struct Beneath(File);

impl Files for Beneath {
    fn read(&self, rel: &Path) -> io::Result<Vec<u8>> {
        use std::io::Read;
        if !plain(rel) || rel.is_absolute() {
            return Err(io::Error::new(
                io::ErrorKind::PermissionDenied,
                "not a path below the dataset",
            ));
        }
        let mut f = beneath::open_file(&self.0, rel)?;
        let mut bytes = Vec::new();
        f.read_to_end(&mut bytes)?;
        Ok(bytes)
    }
}

/// Opening below a directory handle without ever leaving it.
#[cfg(target_os = "linux")]
mod beneath {
    use std::fs::File;
    use std::io;
    use std::path::Path;

    use rustix::fs::{Mode, OFlags, ResolveFlags, openat2};

    fn open(dir: &File, rel: &Path, flags: OFlags) -> io::Result<File> {
        let fd = openat2(
            dir,
            rel,
            flags | OFlags::RDONLY | OFlags::CLOEXEC,
            Mode::empty(),
            ResolveFlags::BENEATH | ResolveFlags::NO_MAGICLINKS,
        )?;
        Ok(File::from(fd))
    }

    pub fn open_dir(dir: &File, rel: &Path) -> io::Result<File> {
        open(dir, rel, OFlags::DIRECTORY)
    }

    pub fn open_file(dir: &File, rel: &Path) -> io::Result<File> {
        open(dir, rel, OFlags::empty())
    }
}

/// Elsewhere: by path, checked to stay below the directory after resolution (racy where
/// `openat2` is missing; Linux servers use the kernel's check above).
#[cfg(not(target_os = "linux"))]
mod beneath {
    compile_error!("dataset roots need openat2 (Linux)");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn references_resolve_only_inside_the_roots() {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path().join("data");
        let outside = dir.path().join("private");
        std::fs::create_dir_all(root.join("a.zarr")).expect("a");
        std::fs::create_dir_all(root.join("sub/b.zarr")).expect("b");
        std::fs::create_dir_all(outside.join("secret.zarr")).expect("secret");
        std::fs::write(root.join("a.zarr/.zgroup"), "{}").expect("zgroup");
        std::os::unix::fs::symlink(outside.join("secret.zarr"), root.join("link.zarr"))
            .expect("link");
        std::os::unix::fs::symlink(outside.join("gone.zarr"), root.join("dangling.zarr"))
            .expect("dangling");
        std::os::unix::fs::symlink("../private/secret.zarr", root.join("up.zarr")).expect("up");
        std::os::unix::fs::symlink("a.zarr", root.join("inner.zarr")).expect("inner");
        let roots = [DatasetRoot::new(&root).expect("root")];
        let canonical = root.canonicalize().expect("canonical");
        let ok = |r: &str| resolve(&roots, r).ok().map(|d| d.path);
        let outside_ = |r: &str| matches!(resolve(&roots, r), Err(Refusal::Outside));
        assert_eq!(ok("a.zarr"), Some(canonical.join("a.zarr")));
        assert_eq!(ok("sub/b.zarr"), Some(canonical.join("sub/b.zarr")));
        assert_eq!(
            ok(root.join("a.zarr").to_str().expect("utf-8")),
            Some(canonical.join("a.zarr"))
        );
        assert!(matches!(
            resolve(&roots, "nope.zarr"),
            Err(Refusal::Missing)
        ));
        // Outside, existing or not, lexically or through a symlink: the same refusal.
        for r in [
            outside.join("secret.zarr").display().to_string(),
            outside.join("missing.zarr").display().to_string(),
            "../private/secret.zarr".into(),
            "sub/../a.zarr".into(),
            "./a.zarr".into(),
            format!("{}/../private/secret.zarr", root.display()),
            format!("{}/../data/a.zarr", root.display()),
            format!("/etc/../{}/a.zarr", root.display()),
            format!("/no-such-dir/../{}/a.zarr", root.display()),
            "/etc/passwd".into(),
            "link.zarr".into(),
            "dangling.zarr".into(),
            "dangling.zarr/scenes".into(),
            "up.zarr".into(),
        ] {
            assert!(outside_(&r), "{r}");
        }
        // A symlink that stays inside is followed; files are read below the dataset only.
        let inner = resolve(&roots, "inner.zarr").expect("inner");
        assert_eq!(inner.files.read(Path::new(".zgroup")).expect("read"), b"{}");
        assert!(inner.files.read(Path::new("../link.zarr")).is_err());
        assert!(inner.files.read(Path::new("/etc/passwd")).is_err());
        // No roots: nothing resolves.
        assert!(matches!(resolve(&[], "a.zarr"), Err(Refusal::Outside)));
    }

    /// A directory of a dataset swapped for a symlink out of the root after the dataset was
    /// opened is refused when read, never followed.
    #[test]
    fn a_directory_swapped_for_a_symlink_is_not_followed() {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path().join("data");
        std::fs::create_dir_all(root.join("a.zarr/scenes")).expect("a");
        std::fs::write(root.join("a.zarr/scenes/0"), "inside").expect("chunk");
        std::fs::create_dir_all(dir.path().join("private")).expect("private");
        std::fs::write(dir.path().join("private/0"), "secret").expect("secret");
        let roots = [DatasetRoot::new(&root).expect("root")];
        let d = resolve(&roots, "a.zarr").expect("a");
        assert_eq!(
            d.files.read(Path::new("scenes/0")).expect("read"),
            b"inside"
        );
        std::fs::remove_dir_all(root.join("a.zarr/scenes")).expect("rm");
        std::os::unix::fs::symlink(dir.path().join("private"), root.join("a.zarr/scenes"))
            .expect("swap");
        let e = d.files.read(Path::new("scenes/0")).expect_err("escaped");
        assert_ne!(e.kind(), io::ErrorKind::NotFound, "{e}");
    }
}
