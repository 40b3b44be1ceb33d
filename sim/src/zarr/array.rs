//! One zarr v2 array of packed records, read lazily chunk by chunk.
//!
//! The full Lyft training set has hundreds of millions of agent records, so nothing is read at
//! open time except the `.zarray`; a range read decodes only the chunks it touches. The last
//! few decoded chunks are kept in a small cache behind a mutex (the array is `Send + Sync`, and
//! the lock is not held while a chunk is read or decoded).

use std::collections::VecDeque;
use std::marker::PhantomData;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use super::blosc;
use super::error::ZarrError;
use super::meta::{ArrayMeta, ChunkCodec, read_array_meta};
use super::records::Record;

/// Decoded chunks kept per array.
const CACHE_CHUNKS: usize = 4;

/// Largest decoded chunk accepted from a `.zarray` (guards against absurd allocations).
const MAX_CHUNK_BYTES: usize = 1 << 30;

/// A lazily read one-dimensional array of records of type `R`.
#[derive(Debug)]
pub struct ZarrArray<R: Record> {
    dir: PathBuf,
    meta: ArrayMeta,
    /// Most recently used last.
    cache: Mutex<VecDeque<(usize, Arc<Vec<u8>>)>>,
    _record: PhantomData<fn() -> R>,
}

impl<R: Record> ZarrArray<R> {
    /// Opens the array folder `dir`, reading and checking its `.zarray` only.
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, ZarrError> {
        let dir = dir.into();
        let meta_path = dir.join(".zarray");
        let meta = read_array_meta(&meta_path, R::FIELDS)?;
        if meta.chunk_len.saturating_mul(R::SIZE) > MAX_CHUNK_BYTES {
            return Err(ZarrError::InvalidMetadata {
                path: meta_path,
                problem: format!(
                    "chunks of {} records ({} bytes each) exceed the {MAX_CHUNK_BYTES}-byte limit",
                    meta.chunk_len,
                    R::SIZE
                ),
            });
        }
        Ok(Self {
            dir,
            meta,
            cache: Mutex::new(VecDeque::new()),
            _record: PhantomData,
        })
    }

    /// The array's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Number of records (the `.zarray` shape).
    pub fn len(&self) -> usize {
        self.meta.len
    }

    pub fn is_empty(&self) -> bool {
        self.meta.len == 0
    }

    /// Records per chunk.
    pub fn chunk_len(&self) -> usize {
        self.meta.chunk_len
    }

    /// Number of chunk files the array's records occupy.
    pub fn num_chunks(&self) -> usize {
        self.meta.len.div_ceil(self.meta.chunk_len)
    }

    /// The chunks' compression.
    pub fn codec(&self) -> ChunkCodec {
        self.meta.codec
    }

    /// Path of chunk file `index`.
    pub fn chunk_path(&self, index: usize) -> PathBuf {
        self.dir.join(index.to_string())
    }

    /// Reads and decodes chunk `index` without the cache: `chunk_len() * R::SIZE` bytes (the
    /// last chunk is stored full size; records past `len()` are padding).
    pub fn decode_chunk(&self, index: usize) -> Result<Vec<u8>, ZarrError> {
        let path = self.chunk_path(index);
        let expected = self.meta.chunk_len * R::SIZE;
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(ZarrError::Missing {
                    path,
                    what: "chunk file",
                });
            }
            Err(e) => return Err(ZarrError::io(path, e)),
        };
        match self.meta.codec {
            ChunkCodec::Raw => {
                if bytes.len() != expected {
                    return Err(ZarrError::ChunkSize {
                        path,
                        expected,
                        actual: bytes.len(),
                    });
                }
                Ok(bytes)
            }
            ChunkCodec::BloscLz4 { .. } => blosc::decode(&bytes, expected)
                .map_err(|source| ZarrError::CorruptChunk { path, source }),
        }
    }

    /// Chunk `index`, decoded, from the cache or from disk.
    pub fn chunk(&self, index: usize) -> Result<Arc<Vec<u8>>, ZarrError> {
        if let Some(hit) = self.cache_get(index) {
            return Ok(hit);
        }
        let data = Arc::new(self.decode_chunk(index)?);
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if !cache.iter().any(|(i, _)| *i == index) {
            if cache.len() >= CACHE_CHUNKS {
                cache.pop_front();
            }
            cache.push_back((index, Arc::clone(&data)));
        }
        Ok(data)
    }

    fn cache_get(&self, index: usize) -> Option<Arc<Vec<u8>>> {
        // A poisoned lock only means another reader panicked mid-update of a plain list.
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        let pos = cache.iter().position(|(i, _)| *i == index)?;
        let entry = cache.remove(pos)?;
        let data = Arc::clone(&entry.1);
        cache.push_back(entry);
        Some(data)
    }

    /// Records `range` (global indices), decoding only the chunks the range touches.
    pub fn read(&self, range: Range<usize>) -> Result<Vec<R>, ZarrError> {
        if range.start > range.end || range.end > self.meta.len {
            return Err(ZarrError::RangeOutOfBounds {
                path: self.dir.clone(),
                start: range.start,
                end: range.end,
                len: self.meta.len,
            });
        }
        let mut out = Vec::with_capacity(range.len());
        let chunk_len = self.meta.chunk_len;
        let mut next = range.start;
        while next < range.end {
            let c = next / chunk_len;
            let chunk_start = c * chunk_len;
            let hi = range.end.min(chunk_start + chunk_len);
            let data = self.chunk(c)?;
            let bytes = data
                .get((next - chunk_start) * R::SIZE..(hi - chunk_start) * R::SIZE)
                .ok_or_else(|| ZarrError::ChunkSize {
                    path: self.chunk_path(c),
                    expected: chunk_len * R::SIZE,
                    actual: data.len(),
                })?;
            for (k, rec) in bytes.chunks_exact(R::SIZE).enumerate() {
                let r = R::decode(rec).map_err(|e| ZarrError::CorruptRecord {
                    path: self.chunk_path(c),
                    index: next + k,
                    field: e.field,
                    problem: e.problem,
                })?;
                out.push(r);
            }
            next = hi;
        }
        Ok(out)
    }

    /// Every record of the array.
    pub fn read_all(&self) -> Result<Vec<R>, ZarrError> {
        self.read(0..self.meta.len)
    }
}
