//! Python values as pickle protocol 3, numpy arrays included.
//!
//! A ScenarioNet scenario file is a pickled dict whose states are numpy arrays: MetaDrive reads
//! `metadata["ts"].shape`, slices positions with `[..., :2]` and shifts them in place, so lists
//! will not do. serde-pickle (which writes the index files, see [`crate::scenarionet`]) writes
//! Python builtins only, with no way to name a class, so this module writes the few opcodes a
//! numpy array takes, exactly as numpy's own `ndarray.__reduce__` spells them for protocols 2
//! to 4: `numpy.core.multiarray._reconstruct(ndarray, (0,), b"b")` and then `__setstate__`
//! with the shape, the dtype and the raw little-endian bytes. That path is the one numpy 1.x
//! and 2.x both load (numpy 2 keeps `numpy.core.multiarray._reconstruct` for old pickles), and
//! the array it rebuilds owns a writable buffer.
//!
//! [`Py`] also implements `serde::Serialize`, arrays as nested lists, so the same tree can be
//! written with serde-pickle where a document must hold builtins only (ScenarioNet's
//! `dataset_summary.pkl` strips arrays the same way).

use serde::ser::{SerializeMap, SerializeSeq};

/// A Python value.
#[derive(Debug, Clone, PartialEq)]
pub enum Py {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    List(Vec<Py>),
    Tuple(Vec<Py>),
    /// Keys in insertion order (Python dicts keep it).
    Dict(Vec<(Py, Py)>),
    Array(NdArray),
}

impl From<&str> for Py {
    fn from(s: &str) -> Self {
        Py::Str(s.to_string())
    }
}

impl From<String> for Py {
    fn from(s: String) -> Self {
        Py::Str(s)
    }
}

impl From<f64> for Py {
    fn from(v: f64) -> Self {
        Py::Float(v)
    }
}

impl From<bool> for Py {
    fn from(v: bool) -> Self {
        Py::Bool(v)
    }
}

impl Py {
    /// An int; values above `i64::MAX` do not occur in a scenario (combination indices are
    /// below 2^63 for any M a search can run) and saturate.
    pub fn int(v: impl TryInto<i64>) -> Py {
        Py::Int(v.try_into().unwrap_or(i64::MAX))
    }

    /// A dict with string keys.
    pub fn dict<K: Into<String>>(items: impl IntoIterator<Item = (K, Py)>) -> Py {
        Py::Dict(
            items
                .into_iter()
                .map(|(k, v)| (Py::Str(k.into()), v))
                .collect(),
        )
    }
}

/// A C-ordered numpy array of float64 or bool.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub shape: Vec<usize>,
    pub data: ArrayData,
}

/// The elements of an [`NdArray`], flattened in C order.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    F64(Vec<f64>),
    Bool(Vec<bool>),
}

impl NdArray {
    /// A float64 array; `data.len()` must be the product of `shape` (checked by the caller's
    /// construction: every array here is built row by row from the same step count).
    pub fn f64(shape: &[usize], data: Vec<f64>) -> NdArray {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        NdArray {
            shape: shape.to_vec(),
            data: ArrayData::F64(data),
        }
    }

    pub fn bool(data: Vec<bool>) -> NdArray {
        NdArray {
            shape: vec![data.len()],
            data: ArrayData::Bool(data),
        }
    }

    /// numpy's dtype string, its byte-order character and the raw bytes.
    fn dtype_and_bytes(&self) -> (&'static str, &'static str, Vec<u8>) {
        match &self.data {
            ArrayData::F64(v) => ("f8", "<", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            ArrayData::Bool(v) => ("b1", "|", v.iter().map(|&b| u8::from(b)).collect()),
        }
    }
}

mod op {
    pub const PROTO: u8 = 0x80;
    pub const STOP: u8 = b'.';
    pub const NONE: u8 = b'N';
    pub const NEWTRUE: u8 = 0x88;
    pub const NEWFALSE: u8 = 0x89;
    pub const BININT: u8 = b'J';
    pub const LONG1: u8 = 0x8a;
    pub const BINFLOAT: u8 = b'G';
    pub const BINUNICODE: u8 = b'X';
    pub const SHORT_BINBYTES: u8 = b'C';
    pub const BINBYTES: u8 = b'B';
    pub const EMPTY_LIST: u8 = b']';
    pub const EMPTY_DICT: u8 = b'}';
    pub const EMPTY_TUPLE: u8 = b')';
    pub const MARK: u8 = b'(';
    pub const APPENDS: u8 = b'e';
    pub const SETITEMS: u8 = b'u';
    pub const TUPLE: u8 = b't';
    pub const GLOBAL: u8 = b'c';
    pub const REDUCE: u8 = b'R';
    pub const BUILD: u8 = b'b';
}

/// `v` pickled with protocol 3 (Python 3.0 and later read it).
pub fn dumps(v: &Py) -> Vec<u8> {
    let mut out = vec![op::PROTO, 3];
    write(&mut out, v);
    out.push(op::STOP);
    out
}

fn write(out: &mut Vec<u8>, v: &Py) {
    match v {
        Py::None => out.push(op::NONE),
        Py::Bool(true) => out.push(op::NEWTRUE),
        Py::Bool(false) => out.push(op::NEWFALSE),
        Py::Int(i) => write_int(out, *i),
        Py::Float(f) => {
            out.push(op::BINFLOAT);
            out.extend_from_slice(&f.to_be_bytes());
        }
        Py::Str(s) => write_str(out, s),
        Py::List(items) => {
            out.push(op::EMPTY_LIST);
            if !items.is_empty() {
                out.push(op::MARK);
                items.iter().for_each(|i| write(out, i));
                out.push(op::APPENDS);
            }
        }
        Py::Tuple(items) if items.is_empty() => out.push(op::EMPTY_TUPLE),
        Py::Tuple(items) => {
            out.push(op::MARK);
            items.iter().for_each(|i| write(out, i));
            out.push(op::TUPLE);
        }
        Py::Dict(items) => {
            out.push(op::EMPTY_DICT);
            if !items.is_empty() {
                out.push(op::MARK);
                for (k, v) in items {
                    write(out, k);
                    write(out, v);
                }
                out.push(op::SETITEMS);
            }
        }
        Py::Array(a) => write_array(out, a),
    }
}

fn write_int(out: &mut Vec<u8>, i: i64) {
    match i32::try_from(i) {
        Ok(small) => {
            out.push(op::BININT);
            out.extend_from_slice(&small.to_le_bytes());
        }
        Err(_) => {
            // Little-endian two's complement, 8 bytes (enough for any i64).
            out.push(op::LONG1);
            out.push(8);
            out.extend_from_slice(&i.to_le_bytes());
        }
    }
}

fn write_str(out: &mut Vec<u8>, s: &str) {
    out.push(op::BINUNICODE);
    out.extend_from_slice(&len_u32(s.len()).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn write_bytes(out: &mut Vec<u8>, b: &[u8]) {
    match u8::try_from(b.len()) {
        Ok(n) => {
            out.push(op::SHORT_BINBYTES);
            out.push(n);
        }
        Err(_) => {
            out.push(op::BINBYTES);
            out.extend_from_slice(&len_u32(b.len()).to_le_bytes());
        }
    }
    out.extend_from_slice(b);
}

/// Lengths in a scenario are far below 4 GiB (a window is tens of steps); a longer one would
/// be a bug upstream, and saturating keeps this infallible.
fn len_u32(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

fn write_global(out: &mut Vec<u8>, module: &str, name: &str) {
    out.push(op::GLOBAL);
    out.extend_from_slice(module.as_bytes());
    out.push(b'\n');
    out.extend_from_slice(name.as_bytes());
    out.push(b'\n');
}

/// `numpy.core.multiarray._reconstruct(numpy.ndarray, (0,), b"b")`, then `__setstate__((1,
/// shape, dtype, False, raw))`, as numpy pickles an array.
fn write_array(out: &mut Vec<u8>, a: &NdArray) {
    let (dtype, order, raw) = a.dtype_and_bytes();
    write_global(out, "numpy.core.multiarray", "_reconstruct");
    out.push(op::MARK);
    write_global(out, "numpy", "ndarray");
    write(out, &Py::Tuple(vec![Py::Int(0)]));
    write_bytes(out, b"b");
    out.push(op::TUPLE);
    out.push(op::REDUCE);
    out.push(op::MARK);
    write(out, &Py::Int(1));
    write(
        out,
        &Py::Tuple(a.shape.iter().map(|&n| Py::int(n)).collect()),
    );
    write_dtype(out, dtype, order);
    write(out, &Py::Bool(false));
    write_bytes(out, &raw);
    out.push(op::TUPLE);
    out.push(op::BUILD);
}

/// `numpy.dtype(name, False, True)` with its `__setstate__((3, order, None, None, None, -1,
/// -1, 0))`.
fn write_dtype(out: &mut Vec<u8>, name: &str, order: &str) {
    write_global(out, "numpy", "dtype");
    write(
        out,
        &Py::Tuple(vec![name.into(), Py::Bool(false), Py::Bool(true)]),
    );
    out.push(op::REDUCE);
    write(
        out,
        &Py::Tuple(vec![
            Py::Int(3),
            order.into(),
            Py::None,
            Py::None,
            Py::None,
            Py::Int(-1),
            Py::Int(-1),
            Py::Int(0),
        ]),
    );
    out.push(op::BUILD);
}

impl serde::Serialize for Py {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Py::None => s.serialize_none(),
            Py::Bool(b) => s.serialize_bool(*b),
            Py::Int(i) => s.serialize_i64(*i),
            Py::Float(f) => s.serialize_f64(*f),
            Py::Str(t) => s.serialize_str(t),
            Py::List(items) | Py::Tuple(items) => {
                let mut seq = s.serialize_seq(Some(items.len()))?;
                for i in items {
                    seq.serialize_element(i)?;
                }
                seq.end()
            }
            Py::Dict(items) => {
                let mut map = s.serialize_map(Some(items.len()))?;
                for (k, v) in items {
                    map.serialize_entry(k, v)?;
                }
                map.end()
            }
            Py::Array(a) => a.to_lists().serialize(s),
        }
    }
}

impl NdArray {
    /// The array as nested lists (what `ndarray.tolist()` gives).
    pub fn to_lists(&self) -> Py {
        let items: Vec<Py> = match &self.data {
            ArrayData::F64(v) => v.iter().map(|&x| Py::Float(x)).collect(),
            ArrayData::Bool(v) => v.iter().map(|&b| Py::Bool(b)).collect(),
        };
        nest(&self.shape, items)
    }
}

fn nest(shape: &[usize], items: Vec<Py>) -> Py {
    match shape {
        [] | [_] => Py::List(items),
        [_, rest @ ..] => {
            let row: usize = rest.iter().product::<usize>().max(1);
            let mut rows = Vec::new();
            let mut it = items.into_iter();
            loop {
                let chunk: Vec<Py> = it.by_ref().take(row).collect();
                if chunk.is_empty() {
                    break;
                }
                rows.push(nest(rest, chunk));
            }
            Py::List(rows)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The opcodes of a small dict, byte for byte as CPython's `pickle.dumps(..., protocol=3)`
    /// writes them (checked with `pickletools.dis`), so the stream is what Python expects.
    #[test]
    fn builtins_match_cpython_protocol_3() {
        let v = Py::dict([
            ("a", Py::Int(1)),
            ("b", Py::List(vec![Py::Bool(true), Py::None])),
        ]);
        let mut want = vec![0x80, 3, b'}', b'('];
        want.extend(b"X\x01\x00\x00\x00a");
        want.extend(b"J\x01\x00\x00\x00");
        want.extend(b"X\x01\x00\x00\x00b");
        want.extend([b']', b'(', 0x88, b'N', b'e']);
        want.extend([b'u', b'.']);
        assert_eq!(dumps(&v), want);
    }

    #[test]
    fn arrays_nest_as_lists_for_builtin_only_documents() {
        let a = NdArray::f64(&[2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let lists = a.to_lists();
        assert_eq!(
            lists,
            Py::List(vec![
                Py::List(vec![Py::Float(1.0), Py::Float(2.0), Py::Float(3.0)]),
                Py::List(vec![Py::Float(4.0), Py::Float(5.0), Py::Float(6.0)]),
            ])
        );
        let bytes = serde_pickle::to_vec(&Py::Array(a), serde_pickle::SerOptions::new())
            .expect("serde-pickle");
        let back: Vec<Vec<f64>> =
            serde_pickle::from_slice(&bytes, serde_pickle::DeOptions::new()).expect("read");
        assert_eq!(back, vec![vec![1.0, 2.0, 3.0], vec![4.0, 5.0, 6.0]]);
    }

    #[test]
    fn large_ints_and_long_strings_use_the_wide_opcodes() {
        let big = dumps(&Py::Int(1 << 40));
        assert_eq!(&big[2..4], &[op::LONG1, 8]);
        let long = "x".repeat(300);
        let bytes = dumps(&Py::Str(long.clone()));
        assert_eq!(bytes[2], op::BINUNICODE);
        assert_eq!(&bytes[3..7], &300u32.to_le_bytes());
        let mut out = Vec::new();
        write_bytes(&mut out, &[0; 300]);
        assert_eq!(out[0], op::BINBYTES);
    }
}
