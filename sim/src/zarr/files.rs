//! Where a dataset's files come from: [`Files`] reads a file by its path relative to the
//! dataset's folder. [`Folder`] reads a folder of the filesystem by path (what `ZarrDataset::open`
//! uses); a server that must keep reads inside a directory it opened once supplies its own
//! (the coordinator reads below a directory handle, so a symlink swapped in meanwhile cannot
//! lead outside it). Errors name files by the dataset's shown path joined with the relative
//! one, so a reader decides what its errors reveal.

use std::fmt;
use std::io;
use std::path::{Path, PathBuf};

/// Reads a dataset's files by their path relative to its folder.
pub trait Files: Send + Sync + fmt::Debug {
    /// The bytes of the file at `rel` (relative, never containing `..`).
    fn read(&self, rel: &Path) -> io::Result<Vec<u8>>;
}

/// A folder of the filesystem, read by path.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Folder(pub PathBuf);

impl Files for Folder {
    fn read(&self, rel: &Path) -> io::Result<Vec<u8>> {
        std::fs::read(self.0.join(rel))
    }
}
