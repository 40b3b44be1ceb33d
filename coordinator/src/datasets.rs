//! Dataset roots: the only directories whose datasets a SubmitBatch dataset reference may name.
//!
//! A reference is read by the coordinator, with the coordinator's permissions, so without roots
//! any client could make it open any path on its filesystem and learn from the answer whether
//! that path exists. A reference is resolved only under the configured roots (canonicalised
//! when the coordinator opens): a relative one against each root in turn, an absolute one only
//! when it lies under a root. Symlinks and `..` are resolved by the filesystem
//! (`canonicalize`) and the result must still lie under the root, so neither can escape.
//!
//! A reference outside every root is refused with one message whatever the path, so the answer
//! never says whether it exists: an absolute path that is not lexically under a root is
//! refused without touching the filesystem, and one that needs the filesystem to tell (`..`, a
//! symlink) is refused the same way when it is missing. Only inside the roots may the answer
//! say that a dataset is missing.

use std::io;
use std::path::{Component, Path, PathBuf};

/// A configured root: the path as given and its canonical form.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetRoot {
    pub given: PathBuf,
    pub canonical: PathBuf,
}

impl DatasetRoot {
    /// Canonicalises `given` (it must exist and be a directory).
    pub fn new(given: &Path) -> io::Result<DatasetRoot> {
        let canonical = given.canonicalize()?;
        if !canonical.is_dir() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "not a directory",
            ));
        }
        Ok(DatasetRoot {
            given: given.to_path_buf(),
            canonical,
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

fn has_parent_dir(p: &Path) -> bool {
    p.components().any(|c| c == Component::ParentDir)
}

/// Resolves `reference` under `roots` to the canonical path to read.
pub fn resolve(roots: &[DatasetRoot], reference: &str) -> Result<PathBuf, Refusal> {
    let p = Path::new(reference);
    if p.is_absolute() {
        if !has_parent_dir(p) {
            for r in roots {
                for base in [&r.canonical, &r.given] {
                    if let Ok(rest) = p.strip_prefix(base) {
                        return within(&r.canonical, rest);
                    }
                }
            }
            return Err(Refusal::Outside);
        }
        // Only the filesystem can tell where `..` leads: inside a root and existing, or refused.
        return match p.canonicalize() {
            Ok(c) if roots.iter().any(|r| c.starts_with(&r.canonical)) => Ok(c),
            _ => Err(Refusal::Outside),
        };
    }
    let mut missing = false;
    for r in roots {
        match within(&r.canonical, p) {
            Ok(c) => return Ok(c),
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

/// `rest` under the canonical `root`.
fn within(root: &Path, rest: &Path) -> Result<PathBuf, Refusal> {
    let candidate = root.join(rest);
    match candidate.canonicalize() {
        Ok(c) if c.starts_with(root) => Ok(c),
        Ok(_) => Err(Refusal::Outside),
        // Missing: say so only when what exists of the path is provably inside the root (no
        // `..`, no symlink on the way), or a dangling link would tell what lies outside.
        Err(_) if has_parent_dir(rest) => Err(Refusal::Outside),
        Err(_) => {
            for a in candidate.ancestors() {
                let Ok(meta) = std::fs::symlink_metadata(a) else {
                    continue;
                };
                if meta.file_type().is_symlink() {
                    return Err(Refusal::Outside);
                }
                return match a.canonicalize() {
                    Ok(c) if c.starts_with(root) => Err(Refusal::Missing),
                    _ => Err(Refusal::Outside),
                };
            }
            Err(Refusal::Outside)
        }
    }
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
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(outside.join("secret.zarr"), root.join("link.zarr"))
                .expect("link");
            std::os::unix::fs::symlink(outside.join("gone.zarr"), root.join("dangling.zarr"))
                .expect("dangling");
            std::os::unix::fs::symlink(root.join("a.zarr"), root.join("inner.zarr"))
                .expect("inner");
        }
        let roots = [DatasetRoot::new(&root).expect("root")];
        let canonical = root.canonicalize().expect("canonical");
        let ok = |r: &str| resolve(&roots, r).ok();
        let outside_ = |r: &str| matches!(resolve(&roots, r), Err(Refusal::Outside));
        assert_eq!(ok("a.zarr"), Some(canonical.join("a.zarr")));
        assert_eq!(ok("sub/b.zarr"), Some(canonical.join("sub/b.zarr")));
        assert_eq!(ok("sub/../a.zarr"), Some(canonical.join("a.zarr")));
        assert_eq!(
            ok(root.join("a.zarr").to_str().expect("utf-8")),
            Some(canonical.join("a.zarr"))
        );
        assert!(matches!(
            resolve(&roots, "nope.zarr"),
            Err(Refusal::Missing)
        ));
        // Outside, existing or not: the same refusal.
        for r in [
            outside
                .join("secret.zarr")
                .to_str()
                .expect("utf-8")
                .to_string(),
            outside
                .join("missing.zarr")
                .to_str()
                .expect("utf-8")
                .to_string(),
            "../private/secret.zarr".into(),
            "../private/missing.zarr".into(),
            format!("{}/../private/secret.zarr", root.display()),
            format!("{}/../private/missing.zarr", root.display()),
            "/etc/passwd".into(),
        ] {
            assert!(outside_(&r), "{r}");
        }
        #[cfg(unix)]
        {
            assert!(outside_("link.zarr"));
            assert!(outside_("dangling.zarr"));
            assert!(outside_("dangling.zarr/scenes"));
            assert_eq!(ok("inner.zarr"), Some(canonical.join("a.zarr")));
        }
        // No roots: nothing resolves.
        assert!(matches!(resolve(&[], "a.zarr"), Err(Refusal::Outside)));
    }
}
