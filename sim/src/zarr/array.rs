//! One zarr v2 array of packed records, read lazily chunk by chunk.
//!
//! The full Lyft training set has hundreds of millions of agent records, so nothing is read at
//! open time except the `.zarray`; a range read reads only the chunk files it touches and, in a
//! blosc chunk, decodes only the blosc blocks (~128 KiB each) holding the requested records.
//! The last few chunks used are kept in a small cache (file bytes plus the blocks decoded so
//! far). The array is `Send + Sync`: the cache list has its own mutex, held only for lookups,
//! and each cached chunk has a mutex held while its blocks are decoded and its records copied
//! out, so threads reading different chunks do not wait for each other.

use std::collections::VecDeque;
use std::marker::PhantomData;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use super::blosc;
use super::error::ZarrError;
use super::files::{Files, Folder};
use super::meta::{ArrayMeta, ChunkCodec, parse_array_meta, read_file_in};
use super::records::Record;

/// Decoded chunks kept per array.
const CACHE_CHUNKS: usize = 4;

/// Largest decoded chunk accepted from a `.zarray` (guards against absurd allocations).
const MAX_CHUNK_BYTES: usize = 1 << 30;

/// One chunk as far as it has been decoded.
#[derive(Debug)]
struct ChunkState {
    /// The chunk file's bytes while blocks remain to be decoded (blosc), else empty.
    file: Vec<u8>,
    /// Uncompressed chunk, valid where `done` says so.
    data: Vec<u8>,
    /// Per blosc block: decoded yet? Empty for raw chunks (all valid).
    done: Vec<bool>,
}

type CachedChunk = Arc<Mutex<ChunkState>>;

/// Most records reserved up front by one range read.
const MAX_PREALLOC: usize = 1 << 20;

/// A lazily read one-dimensional array of records of type `R`.
#[derive(Debug)]
pub struct ZarrArray<R: Record> {
    /// The folder as errors name it.
    dir: PathBuf,
    /// Where its files are read, and the folder's path there.
    files: Arc<dyn Files>,
    rel: PathBuf,
    meta: ArrayMeta,
    /// Most recently used last.
    cache: Mutex<VecDeque<(usize, CachedChunk)>>,
    _record: PhantomData<fn() -> R>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A poisoned lock only means another reader panicked; the state stays consistent because
    // `done` flags are set only after a block is fully decoded.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl<R: Record> ZarrArray<R> {
    /// Opens the array folder `dir`, reading and checking its `.zarray` only.
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, ZarrError> {
        let dir = dir.into();
        Self::open_in(Arc::new(Folder(dir.clone())), PathBuf::new(), dir)
    }

    /// Opens the array folder `rel` of `files` (named `shown` in errors), reading and checking
    /// its `.zarray` only.
    pub fn open_in(files: Arc<dyn Files>, rel: PathBuf, shown: PathBuf) -> Result<Self, ZarrError> {
        let dir = shown;
        let meta_path = dir.join(".zarray");
        let text = read_file_in(&*files, &rel.join(".zarray"), &meta_path, ".zarray")?;
        let meta = parse_array_meta(&meta_path, &text, R::FIELDS)?;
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
            files,
            rel,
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

    fn chunk_bytes(&self) -> usize {
        self.meta.chunk_len * R::SIZE
    }

    fn read_file(&self, index: usize) -> Result<Vec<u8>, ZarrError> {
        let path = self.chunk_path(index);
        match self.files.read(&self.rel.join(index.to_string())) {
            Ok(b) => Ok(b),
            Err(e) if crate::zarr::meta::missing(&e) => Err(ZarrError::Missing {
                path,
                what: "chunk file",
            }),
            Err(e) => Err(ZarrError::io(path, e)),
        }
    }

    /// Reads and decodes all of chunk `index`, bypassing the cache: `chunk_len() * R::SIZE`
    /// bytes (the last chunk is stored full size; records past `len()` are padding).
    pub fn decode_chunk(&self, index: usize) -> Result<Vec<u8>, ZarrError> {
        let bytes = self.read_file(index)?;
        decode_chunk_bytes(
            self.meta.codec,
            bytes,
            self.chunk_bytes(),
            &self.chunk_path(index),
        )
    }

    /// Loads chunk `index` (file read and header checked, nothing decoded yet).
    fn load_chunk(&self, index: usize) -> Result<ChunkState, ZarrError> {
        let file = self.read_file(index)?;
        let expected = self.chunk_bytes();
        match self.meta.codec {
            ChunkCodec::Raw if file.len() == expected => Ok(ChunkState {
                file: Vec::new(),
                data: file,
                done: Vec::new(),
            }),
            ChunkCodec::Raw => Err(ZarrError::ChunkSize {
                path: self.chunk_path(index),
                expected,
                actual: file.len(),
            }),
            ChunkCodec::BloscLz4 { .. } => {
                let nblocks = blosc::Frame::parse(&file, expected)
                    .map_err(|source| ZarrError::CorruptChunk {
                        path: self.chunk_path(index),
                        cause: source,
                    })?
                    .nblocks();
                Ok(ChunkState {
                    file,
                    data: vec![0u8; expected],
                    done: vec![false; nblocks],
                })
            }
        }
    }

    /// Chunk `index` from the cache, or loaded and inserted.
    fn chunk(&self, index: usize) -> Result<CachedChunk, ZarrError> {
        {
            let mut cache = lock(&self.cache);
            if let Some(pos) = cache.iter().position(|(i, _)| *i == index)
                && let Some(entry) = cache.remove(pos)
            {
                let chunk = Arc::clone(&entry.1);
                cache.push_back(entry);
                return Ok(chunk);
            }
        }
        let chunk = Arc::new(Mutex::new(self.load_chunk(index)?));
        let mut cache = lock(&self.cache);
        if let Some((_, existing)) = cache.iter().find(|(i, _)| *i == index) {
            return Ok(Arc::clone(existing));
        }
        if cache.len() >= CACHE_CHUNKS {
            cache.pop_front();
        }
        cache.push_back((index, Arc::clone(&chunk)));
        Ok(chunk)
    }

    /// Records `range` (global indices), decoding only the chunks, and within blosc chunks
    /// only the blocks, that the range touches.
    pub fn read(&self, range: Range<usize>) -> Result<Vec<R>, ZarrError> {
        if range.start > range.end || range.end > self.meta.len {
            return Err(ZarrError::RangeOutOfBounds {
                path: self.dir.clone(),
                start: range.start,
                end: range.end,
                len: self.meta.len,
            });
        }
        // Capped: `len` comes from the `.zarray` and must not size an allocation by itself.
        let mut out = Vec::with_capacity(range.len().min(MAX_PREALLOC));
        let chunk_len = self.meta.chunk_len;
        let mut next = range.start;
        while next < range.end {
            let c = next / chunk_len;
            let chunk_start = c * chunk_len;
            let hi = range.end.min(chunk_start + chunk_len);
            let bytes = (next - chunk_start) * R::SIZE..(hi - chunk_start) * R::SIZE;
            let chunk = self.chunk(c)?;
            let mut state = lock(&chunk);
            self.decode_blocks(c, &mut state, bytes.clone())?;
            decode_records(&state.data[bytes], next, &self.chunk_path(c), &mut out)?;
            next = hi;
        }
        Ok(out)
    }

    /// Makes sure the blosc blocks holding uncompressed `bytes` of chunk `c` are decoded.
    fn decode_blocks(
        &self,
        c: usize,
        state: &mut ChunkState,
        bytes: Range<usize>,
    ) -> Result<(), ZarrError> {
        if state.done.is_empty() {
            return Ok(());
        }
        let ChunkState { file, data, done } = state;
        let corrupt = |source| ZarrError::CorruptChunk {
            path: self.chunk_path(c),
            cause: source,
        };
        let frame = blosc::Frame::parse(file, data.len()).map_err(corrupt)?;
        let mut tmp = Vec::new();
        for block in frame.blocks_for(bytes) {
            if !done[block] {
                frame
                    .decode_block(block, &mut data[frame.block_range(block)], &mut tmp)
                    .map_err(corrupt)?;
                done[block] = true;
            }
        }
        if done.iter().all(|d| *d) {
            // Fully decoded: the compressed bytes are no longer needed.
            *file = Vec::new();
            done.clear();
        }
        Ok(())
    }

    /// Every record of the array.
    pub fn read_all(&self) -> Result<Vec<R>, ZarrError> {
        self.read(0..self.meta.len)
    }
}

/// Decodes the file bytes of a chunk read from `path` (named in errors) into its
/// `expected` uncompressed bytes.
pub fn decode_chunk_bytes(
    codec: ChunkCodec,
    bytes: Vec<u8>,
    expected: usize,
    path: &Path,
) -> Result<Vec<u8>, ZarrError> {
    match codec {
        ChunkCodec::Raw if bytes.len() == expected => Ok(bytes),
        ChunkCodec::Raw => Err(ZarrError::ChunkSize {
            path: path.to_path_buf(),
            expected,
            actual: bytes.len(),
        }),
        ChunkCodec::BloscLz4 { .. } => {
            blosc::decode(&bytes, expected).map_err(|source| ZarrError::CorruptChunk {
                path: path.to_path_buf(),
                cause: source,
            })
        }
    }
}

/// Decodes the packed records `bytes` (whole records only; a trailing partial record is
/// ignored) of the chunk file `path`, the first being global record `first_index`, onto `out`.
pub fn decode_records<R: Record>(
    bytes: &[u8],
    first_index: usize,
    path: &Path,
    out: &mut Vec<R>,
) -> Result<(), ZarrError> {
    for (k, rec) in bytes.chunks_exact(R::SIZE).enumerate() {
        let r = R::decode(rec).map_err(|e| ZarrError::CorruptRecord {
            path: path.to_path_buf(),
            index: first_index + k,
            field: e.field,
            problem: e.problem,
        })?;
        out.push(r);
    }
    Ok(())
}
