//! `.zgroup`, `.zattrs` and `.zarray` metadata: parsing with strict checks, and writing in the
//! exact form numcodecs/zarr-python produce (sorted keys, four-space indent, no final newline).
//!
//! The Lyft arrays are one-dimensional arrays of numpy structured dtypes. The dtype of each array
//! must match the expected field list of its record type exactly (names, types, shapes and hence
//! byte offsets), because the records are decoded by fixed offsets.

use std::path::{Path, PathBuf};

use serde_json::{Map, Value, json};

use super::error::ZarrError;

/// One field of a structured dtype: name, numpy type string, sub-array shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldSpec {
    pub name: &'static str,
    /// e.g. `"<f8"`, `"<U16"`.
    pub dtype: &'static str,
    /// Empty for a scalar field.
    pub shape: &'static [u64],
}

impl FieldSpec {
    /// Bytes taken by this field in a packed record.
    pub fn size(&self) -> usize {
        let elem = match self.dtype {
            "<U16" => 64,
            t => t
                .get(2..)
                .and_then(|n| n.parse::<usize>().ok())
                .unwrap_or(0),
        };
        elem * self.shape.iter().product::<u64>() as usize
    }
}

/// The compression of an array's chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkCodec {
    /// `"compressor": null`: chunks are the raw record bytes.
    Raw,
    /// blosc with LZ4; `shuffle` is the numcodecs shuffle mode (0 none, 1 byte shuffle).
    BloscLz4 { shuffle: bool, clevel: i64 },
}

/// What the reader needs from a `.zarray`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArrayMeta {
    /// Number of records.
    pub len: usize,
    /// Records per chunk.
    pub chunk_len: usize,
    pub codec: ChunkCodec,
}

fn invalid(path: &Path, problem: impl Into<String>) -> ZarrError {
    ZarrError::InvalidMetadata {
        path: path.to_path_buf(),
        problem: problem.into(),
    }
}

/// Reads and parses a JSON metadata file, reporting a missing file as [`ZarrError::Missing`].
pub fn read_json(path: &Path, what: &'static str) -> Result<Map<String, Value>, ZarrError> {
    parse_json(path, &read_file(path, what)?)
}

/// The bytes of the metadata file `path`, a missing file being [`ZarrError::Missing`].
fn read_file(path: &Path, what: &'static str) -> Result<Vec<u8>, ZarrError> {
    read_file_in(&crate::zarr::Folder(PathBuf::new()), path, path, what)
}

/// The bytes of the metadata file `rel` of `files` (named `shown` in errors), a missing file
/// being [`ZarrError::Missing`].
pub fn read_file_in(
    files: &dyn crate::zarr::Files,
    rel: &Path,
    shown: &Path,
    what: &'static str,
) -> Result<Vec<u8>, ZarrError> {
    let path = shown;
    match files.read(rel) {
        Ok(t) => Ok(t),
        // A file where a folder belongs (`README.md/.zgroup`) is as missing as no file.
        Err(e) if missing(&e) => Err(ZarrError::Missing {
            path: path.to_path_buf(),
            what,
        }),
        Err(e) => Err(ZarrError::io(path, e)),
    }
}

/// Whether a read failed because the file is not there (or a component of its path is a
/// file, not a folder).
pub(crate) fn missing(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::NotFound | std::io::ErrorKind::NotADirectory
    )
}

/// Parses the text of a JSON metadata file read from `path` (named in errors): a JSON object.
pub fn parse_json(path: &Path, text: &[u8]) -> Result<Map<String, Value>, ZarrError> {
    match serde_json::from_slice::<Value>(text) {
        Ok(Value::Object(m)) => Ok(m),
        Ok(_) => Err(invalid(path, "not a JSON object")),
        Err(e) => Err(invalid(path, format!("broken JSON: {e}"))),
    }
}

/// Checks a `.zgroup` (`{"zarr_format": 2}`).
pub fn check_group(path: &Path) -> Result<(), ZarrError> {
    check_group_json(path, &read_json(path, ".zgroup (not a zarr group)")?)
}

/// Checks the parsed `.zgroup` read from `path`.
pub fn check_group_json(path: &Path, m: &Map<String, Value>) -> Result<(), ZarrError> {
    match m.get("zarr_format").and_then(Value::as_i64) {
        Some(2) => Ok(()),
        other => Err(invalid(
            path,
            format!("zarr_format must be 2, found {other:?}"),
        )),
    }
}

fn one_dim(path: &Path, m: &Map<String, Value>, key: &str) -> Result<usize, ZarrError> {
    let arr = m
        .get(key)
        .and_then(Value::as_array)
        .ok_or_else(|| invalid(path, format!("`{key}` missing or not a list")))?;
    match arr.as_slice() {
        [v] => v
            .as_u64()
            .and_then(|n| usize::try_from(n).ok())
            .ok_or_else(|| invalid(path, format!("`{key}` must hold a non-negative integer"))),
        _ => Err(invalid(
            path,
            format!(
                "`{key}` must be one-dimensional, found {} dimensions",
                arr.len()
            ),
        )),
    }
}

fn parse_codec(path: &Path, m: &Map<String, Value>) -> Result<ChunkCodec, ZarrError> {
    let unsupported = |codec: String| ZarrError::UnsupportedCodec {
        path: path.to_path_buf(),
        codec,
    };
    match m.get("filters") {
        None | Some(Value::Null) => {}
        Some(Value::Array(a)) if a.is_empty() => {}
        Some(f) => return Err(unsupported(format!("filters {f}"))),
    }
    let c = match m.get("compressor") {
        None => return Err(invalid(path, "`compressor` missing")),
        Some(Value::Null) => return Ok(ChunkCodec::Raw),
        Some(Value::Object(c)) => c,
        Some(other) => return Err(invalid(path, format!("`compressor` is {other}"))),
    };
    let id = c.get("id").and_then(Value::as_str).unwrap_or("<none>");
    if id != "blosc" {
        return Err(unsupported(format!("compressor id {id:?}")));
    }
    let cname = c.get("cname").and_then(Value::as_str).unwrap_or("<none>");
    if cname != "lz4" {
        return Err(unsupported(format!("blosc cname {cname:?} (only lz4)")));
    }
    let shuffle = match c.get("shuffle").and_then(Value::as_i64) {
        Some(0) => false,
        Some(1) => true,
        Some(2) => return Err(unsupported("blosc bit shuffle (shuffle = 2)".into())),
        other => return Err(unsupported(format!("blosc shuffle {other:?}"))),
    };
    let clevel = c.get("clevel").and_then(Value::as_i64).unwrap_or(5);
    Ok(ChunkCodec::BloscLz4 { shuffle, clevel })
}

fn check_dtype(path: &Path, m: &Map<String, Value>, fields: &[FieldSpec]) -> Result<(), ZarrError> {
    let bad = |problem: String| ZarrError::UnsupportedDtype {
        path: path.to_path_buf(),
        problem,
    };
    let list = match m.get("dtype") {
        Some(Value::Array(l)) => l,
        Some(other) => return Err(bad(format!("expected a structured dtype, found {other}"))),
        None => return Err(invalid(path, "`dtype` missing")),
    };
    if list.len() != fields.len() {
        return Err(bad(format!(
            "expected {} fields ({}), found {}",
            fields.len(),
            fields.iter().map(|f| f.name).collect::<Vec<_>>().join(", "),
            list.len()
        )));
    }
    let mut offset = 0;
    for (i, (got, want)) in list.iter().zip(fields).enumerate() {
        let entry = got.as_array().map(Vec::as_slice).unwrap_or_default();
        let name = entry.first().and_then(Value::as_str);
        let ty = entry.get(1).and_then(Value::as_str);
        let shape: Option<Vec<u64>> = match entry.get(2) {
            None => Some(Vec::new()),
            Some(Value::Array(s)) => s.iter().map(Value::as_u64).collect(),
            Some(_) => None,
        };
        let matches = entry.len() <= 3
            && name == Some(want.name)
            && ty == Some(want.dtype)
            && shape.as_deref() == Some(want.shape);
        if !matches {
            return Err(bad(format!(
                "field {i} (byte offset {offset}) is {got}, expected [{:?}, {:?}, {:?}]",
                want.name, want.dtype, want.shape
            )));
        }
        offset += want.size();
    }
    Ok(())
}

/// Reads and checks the `.zarray` at `path` against the expected record `fields`.
pub fn read_array_meta(path: &Path, fields: &[FieldSpec]) -> Result<ArrayMeta, ZarrError> {
    parse_array_meta(path, &read_file(path, ".zarray")?, fields)
}

/// Parses and checks the text of the `.zarray` read from `path` (named in errors) against the
/// expected record `fields`.
pub fn parse_array_meta(
    path: &Path,
    text: &[u8],
    fields: &[FieldSpec],
) -> Result<ArrayMeta, ZarrError> {
    let m = parse_json(path, text)?;
    match m.get("zarr_format").and_then(Value::as_i64) {
        Some(2) => {}
        other => {
            return Err(invalid(
                path,
                format!("zarr_format must be 2, found {other:?}"),
            ));
        }
    }
    let len = one_dim(path, &m, "shape")?;
    let chunk_len = one_dim(path, &m, "chunks")?;
    if chunk_len == 0 {
        return Err(invalid(path, "chunk length 0"));
    }
    match m.get("order").and_then(Value::as_str) {
        Some("C") => {}
        other => {
            return Err(invalid(
                path,
                format!("order must be \"C\", found {other:?}"),
            ));
        }
    }
    let codec = parse_codec(path, &m)?;
    check_dtype(path, &m, fields)?;
    Ok(ArrayMeta {
        len,
        chunk_len,
        codec,
    })
}

/// Standard base64 of `n` zero bytes (the fill value zarr writes for a zeroed record).
fn zero_base64(n: usize) -> String {
    let full = n / 3;
    let mut s = "A".repeat(4 * full);
    match n % 3 {
        1 => s.push_str("AA=="),
        2 => s.push_str("AAA="),
        _ => {}
    }
    s
}

/// Serialises JSON the way Python's `json.dumps(indent=4, sort_keys=True)` does.
pub fn to_python_json(v: &Value) -> String {
    let mut out = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut out, fmt);
    // Sorting is done by building every object from sorted keys (see `sorted`).
    if serde::Serialize::serialize(v, &mut ser).is_err() {
        return String::new();
    }
    String::from_utf8(out).unwrap_or_default()
}

/// A JSON object with its keys in sorted order whatever serde_json's map features are.
fn sorted(mut pairs: Vec<(&str, Value)>) -> Value {
    pairs.sort_by(|a, b| a.0.cmp(b.0));
    Value::Object(pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

/// The `.zarray` document for an array of `len` records in chunks of `chunk_len`.
pub fn array_meta_json(
    fields: &[FieldSpec],
    record_size: usize,
    len: usize,
    chunk_len: usize,
    codec: ChunkCodec,
) -> String {
    let dtype: Vec<Value> = fields
        .iter()
        .map(|f| {
            if f.shape.is_empty() {
                json!([f.name, f.dtype])
            } else {
                json!([f.name, f.dtype, f.shape])
            }
        })
        .collect();
    let compressor = match codec {
        ChunkCodec::Raw => Value::Null,
        ChunkCodec::BloscLz4 { shuffle, clevel } => sorted(vec![
            ("blocksize", json!(0)),
            ("clevel", json!(clevel)),
            ("cname", json!("lz4")),
            ("id", json!("blosc")),
            ("shuffle", json!(i64::from(shuffle))),
        ]),
    };
    to_python_json(&sorted(vec![
        ("chunks", json!([chunk_len])),
        ("compressor", compressor),
        ("dtype", Value::Array(dtype)),
        ("fill_value", json!(zero_base64(record_size))),
        ("filters", Value::Null),
        ("order", json!("C")),
        ("shape", json!([len])),
        ("zarr_format", json!(2)),
    ]))
}

/// The `.zgroup` document.
pub fn group_json() -> String {
    to_python_json(&sorted(vec![("zarr_format", json!(2))]))
}

/// The Lyft perception labels, in `label_probabilities` order.
pub const LABELS: [&str; 17] = [
    "PERCEPTION_LABEL_NOT_SET",
    "PERCEPTION_LABEL_UNKNOWN",
    "PERCEPTION_LABEL_DONTCARE",
    "PERCEPTION_LABEL_CAR",
    "PERCEPTION_LABEL_VAN",
    "PERCEPTION_LABEL_TRAM",
    "PERCEPTION_LABEL_BUS",
    "PERCEPTION_LABEL_TRUCK",
    "PERCEPTION_LABEL_EMERGENCY_VEHICLE",
    "PERCEPTION_LABEL_OTHER_VEHICLE",
    "PERCEPTION_LABEL_BICYCLE",
    "PERCEPTION_LABEL_MOTORCYCLE",
    "PERCEPTION_LABEL_CYCLIST",
    "PERCEPTION_LABEL_MOTORCYCLIST",
    "PERCEPTION_LABEL_PEDESTRIAN",
    "PERCEPTION_LABEL_ANIMAL",
    "AVRESEARCH_LABEL_DONTCARE",
];

/// The group's `.zattrs` document: format version 2 and the label list.
pub fn attrs_json() -> String {
    attrs_json_with(&serde_json::Map::new())
}

/// The group's `.zattrs` with extra attributes beside `format_version` and `labels` (which
/// they cannot replace), keys sorted as zarr-python writes them.
pub fn attrs_json_with(extra: &serde_json::Map<String, Value>) -> String {
    let mut pairs = vec![("format_version", json!(2)), ("labels", json!(LABELS))];
    for (k, v) in extra {
        if k != "format_version" && k != "labels" {
            pairs.push((k.as_str(), v.clone()));
        }
    }
    to_python_json(&sorted(pairs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_base64_matches_python() {
        assert_eq!(zero_base64(3), "AAAA");
        assert_eq!(zero_base64(4), "AAAAAA==");
        assert_eq!(zero_base64(5), "AAAAAAA=");
        assert_eq!(zero_base64(116).len(), 156);
    }

    #[test]
    fn python_json_layout() {
        let s = to_python_json(&sorted(vec![("b", json!([1])), ("a", Value::Null)]));
        assert_eq!(s, "{\n    \"a\": null,\n    \"b\": [\n        1\n    ]\n}");
    }
}
