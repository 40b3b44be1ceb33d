//! Writing a [`DatasetContents`] as a Lyft zarr v2 group that l5kit (and our reader) can open.
//!
//! The output mirrors the real dataset: `.zgroup`, `.zattrs` with `format_version` 2 and the
//! label list, and per array a `.zarray` with the same structured dtype, chunk length, order and
//! fill value as the Lyft files, serialised the way zarr-python does. Chunks are stored full
//! size (the last one zero-padded) either raw or as blosc-1 LZ4 frames with record-sized byte
//! shuffle. Contents are validated completely before the first file is written.

use std::path::{Path, PathBuf};

use tracing::debug;

use super::DatasetContents;
use super::blosc;
use super::dataset::check_contents;
use super::error::ZarrError;
use super::meta::{ChunkCodec, array_meta_json, attrs_json_with, group_json};
use super::records::{AgentRecord, FrameRecord, Record, SceneRecord, TrafficLightFaceRecord};

/// How chunks are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// `"compressor": null`: raw record bytes.
    Raw,
    /// blosc-1 with LZ4 (clevel 5, as in the Lyft files); `shuffle` turns on the byte shuffle
    /// with typesize = record size.
    BloscLz4 { shuffle: bool },
}

impl Default for Compression {
    fn default() -> Self {
        Self::BloscLz4 { shuffle: true }
    }
}

/// Records per chunk of each array; the defaults are the Lyft dataset's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkSizes {
    pub scenes: usize,
    pub frames: usize,
    pub agents: usize,
    pub traffic_light_faces: usize,
}

impl Default for ChunkSizes {
    fn default() -> Self {
        Self {
            scenes: 10_000,
            frames: 10_000,
            agents: 20_000,
            traffic_light_faces: 10_000,
        }
    }
}

/// Options of [`write_dataset`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WriteOptions {
    pub compression: Compression,
    pub chunks: ChunkSizes,
    /// Allow writing into an existing non-empty folder: the four array folders and the group
    /// metadata files are replaced, anything else in the folder is left alone.
    pub overwrite: bool,
}

/// Writes `contents` as a zarr group at `path` (created if needed).
///
/// Fails without writing anything when the contents are invalid (intervals out of range,
/// reversed or not contiguous; strings over 16 characters or with NUL characters; a zero chunk
/// length) or when `path` is a non-empty folder and `options.overwrite` is not set.
pub fn write_dataset(
    path: impl AsRef<Path>,
    contents: &DatasetContents,
    options: &WriteOptions,
) -> Result<(), ZarrError> {
    write_dataset_with_attrs(path, contents, options, &serde_json::Map::new())
}

/// [`write_dataset`] with extra group attributes in `.zattrs` (provenance, for example); l5kit
/// and our reader ignore attributes they do not know.
pub fn write_dataset_with_attrs(
    path: impl AsRef<Path>,
    contents: &DatasetContents,
    options: &WriteOptions,
    attributes: &serde_json::Map<String, serde_json::Value>,
) -> Result<(), ZarrError> {
    let root = path.as_ref();
    check_contents(root, contents)?;
    let c = options.chunks;
    let arrays = [
        encode_array(root, &contents.scenes, c.scenes)?,
        encode_array(root, &contents.frames, c.frames)?,
        encode_array(root, &contents.agents, c.agents)?,
        encode_array(root, &contents.traffic_light_faces, c.traffic_light_faces)?,
    ];
    prepare_dir(root, options.overwrite)?;
    write_file(&root.join(".zgroup"), group_json().as_bytes())?;
    write_file(
        &root.join(".zattrs"),
        attrs_json_with(attributes).as_bytes(),
    )?;
    let codec = match options.compression {
        Compression::Raw => ChunkCodec::Raw,
        Compression::BloscLz4 { shuffle } => ChunkCodec::BloscLz4 { shuffle, clevel: 5 },
    };
    for array in &arrays {
        array.write(codec)?;
    }
    debug!(
        path = %root.display(),
        scenes = contents.scenes.len(),
        frames = contents.frames.len(),
        agents = contents.agents.len(),
        traffic_light_faces = contents.traffic_light_faces.len(),
        ?codec,
        "wrote zarr dataset"
    );
    Ok(())
}

/// One array's records, encoded and ready to be chunked.
struct EncodedArray {
    dir: PathBuf,
    fields: &'static [super::meta::FieldSpec],
    record_size: usize,
    len: usize,
    chunk_len: usize,
    bytes: Vec<u8>,
}

fn encode_array<R: Record>(
    root: &Path,
    records: &[R],
    chunk_len: usize,
) -> Result<EncodedArray, ZarrError> {
    let dir = root.join(R::ARRAY);
    let invalid = |index, field, problem| ZarrError::InvalidContents {
        path: dir.clone(),
        array: R::ARRAY,
        index,
        field,
        problem,
    };
    if chunk_len == 0 {
        return Err(invalid(0, "chunks", "chunk length must be positive".into()));
    }
    let mut bytes = vec![0u8; records.len() * R::SIZE];
    for (i, (r, out)) in records
        .iter()
        .zip(bytes.chunks_exact_mut(R::SIZE))
        .enumerate()
    {
        r.encode(out).map_err(|e| invalid(i, e.field, e.problem))?;
    }
    Ok(EncodedArray {
        dir: dir.clone(),
        fields: R::FIELDS,
        record_size: R::SIZE,
        len: records.len(),
        chunk_len,
        bytes,
    })
}

impl EncodedArray {
    fn write(&self, codec: ChunkCodec) -> Result<(), ZarrError> {
        std::fs::create_dir_all(&self.dir).map_err(|e| ZarrError::io(&self.dir, e))?;
        let meta = array_meta_json(
            self.fields,
            self.record_size,
            self.len,
            self.chunk_len,
            codec,
        );
        write_file(&self.dir.join(".zarray"), meta.as_bytes())?;
        let chunk_bytes = self.chunk_len * self.record_size;
        let mut padded = vec![0u8; chunk_bytes];
        for (index, data) in self.bytes.chunks(chunk_bytes).enumerate() {
            // zarr stores the last chunk full size; the padding is the (zero) fill value.
            padded[..data.len()].copy_from_slice(data);
            padded[data.len()..].fill(0);
            let path = self.dir.join(index.to_string());
            let encoded = match codec {
                ChunkCodec::Raw => None,
                ChunkCodec::BloscLz4 { shuffle, .. } => Some(
                    blosc::encode(&padded, self.record_size, shuffle).map_err(|source| {
                        ZarrError::CorruptChunk {
                            path: path.clone(),
                            cause: source,
                        }
                    })?,
                ),
            };
            write_file(&path, encoded.as_deref().unwrap_or(&padded))?;
        }
        Ok(())
    }
}

/// Creates `root`, or checks that it is empty, or (with `overwrite`) clears what we write.
fn prepare_dir(root: &Path, overwrite: bool) -> Result<(), ZarrError> {
    std::fs::create_dir_all(root).map_err(|e| ZarrError::io(root, e))?;
    let mut entries = std::fs::read_dir(root).map_err(|e| ZarrError::io(root, e))?;
    if entries.next().is_none() {
        return Ok(());
    }
    if !overwrite {
        return Err(ZarrError::NotEmpty {
            path: root.to_path_buf(),
        });
    }
    for name in [
        SceneRecord::ARRAY,
        FrameRecord::ARRAY,
        AgentRecord::ARRAY,
        TrafficLightFaceRecord::ARRAY,
    ] {
        let dir = root.join(name);
        if dir.is_dir() {
            std::fs::remove_dir_all(&dir).map_err(|e| ZarrError::io(&dir, e))?;
        }
    }
    for name in [".zgroup", ".zattrs"] {
        let file = root.join(name);
        if file.is_file() {
            std::fs::remove_file(&file).map_err(|e| ZarrError::io(&file, e))?;
        }
    }
    Ok(())
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ZarrError> {
    std::fs::write(path, bytes).map_err(|e| ZarrError::io(path, e))
}
