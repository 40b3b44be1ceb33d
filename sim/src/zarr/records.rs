//! The four record types of a Lyft zarr dataset, as plain Rust values, and their packed byte
//! layouts.
//!
//! Field names follow l5kit; byte layouts are in `LYFT_FORMAT.md`, in the [`Record::FIELDS`]
//! dtype descriptors and in the `decode`/`encode` functions of this module. Records are packed
//! (the 116-byte agent record is not 8-aligned), so fields are read by byte offset with
//! `from_le_bytes`, never by casting. Strings are numpy `<U16`: 16 UTF-32LE code units, NUL
//! padded at the end.

use serde::{Deserialize, Serialize};

use super::meta::FieldSpec;

/// Number of label classes in `label_probabilities` (see [`crate::scene::AgentClass`]).
pub const NUM_LABELS: usize = 17;

/// One logged scene: a contiguous run of frames from one vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneRecord {
    /// Half-open `[start, end)` range of global frame indices.
    pub frame_index_interval: [i64; 2],
    /// Vehicle name, at most 16 characters.
    pub host: String,
    /// Nanoseconds; does not necessarily match the frames' timestamps.
    pub start_time: i64,
    pub end_time: i64,
}

/// One 10 Hz frame: the ego pose and the agents seen at that instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Nanoseconds.
    pub timestamp: i64,
    /// Half-open range of global agent indices.
    pub agent_index_interval: [i64; 2],
    /// Half-open range of global traffic-light-face indices.
    pub traffic_light_faces_index_interval: [i64; 2],
    /// Metres, world frame.
    pub ego_translation: [f64; 3],
    /// Row-major world_from_ego rotation.
    pub ego_rotation: [[f64; 3]; 3],
}

/// One agent observation in one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentRecord {
    /// Metres, world frame.
    pub centroid: [f64; 2],
    /// (length, width, height) in metres.
    pub extent: [f32; 3],
    /// Radians, counter-clockwise from +x.
    pub yaw: f32,
    /// m/s, world frame (often exactly zero in the real data: derive speeds from positions).
    pub velocity: [f32; 2],
    pub track_id: u64,
    /// Probabilities over the 17 Lyft labels; they sum to 1 and are not one-hot.
    pub label_probabilities: [f32; NUM_LABELS],
}

/// One traffic-light face observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrafficLightFaceRecord {
    pub face_id: String,
    pub traffic_light_id: String,
    /// [active, inactive, unknown] probabilities.
    pub traffic_light_face_status: [f32; 3],
}

/// Why a record's bytes could not be decoded, or a record could not be encoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("field {field}: {problem}")]
pub struct RecordError {
    pub field: &'static str,
    pub problem: String,
}

/// A fixed-size packed record stored in one of the dataset's four arrays.
pub trait Record: Sized + Clone + Send + Sync + 'static {
    /// The array's folder name in the group.
    const ARRAY: &'static str;
    /// Packed record size in bytes.
    const SIZE: usize;
    /// The numpy structured dtype, field by field, as in the array's `.zarray`.
    const FIELDS: &'static [FieldSpec];
    /// Decodes one record from exactly [`Record::SIZE`] bytes.
    fn decode(bytes: &[u8]) -> Result<Self, RecordError>;
    /// Encodes the record into exactly [`Record::SIZE`] bytes.
    fn encode(&self, out: &mut [u8]) -> Result<(), RecordError>;
}

/// Characters in a `<U16` string field.
pub const STRING_CHARS: usize = 16;

fn fixed<'a, const N: usize>(
    bytes: &'a [u8],
    what: &'static str,
) -> Result<&'a [u8; N], RecordError> {
    bytes.try_into().map_err(|_| RecordError {
        field: what,
        problem: format!("record is {} bytes, expected {N}", bytes.len()),
    })
}

fn fixed_mut<'a, const N: usize>(
    bytes: &'a mut [u8],
    what: &'static str,
) -> Result<&'a mut [u8; N], RecordError> {
    let len = bytes.len();
    bytes.try_into().map_err(|_| RecordError {
        field: what,
        problem: format!("output is {len} bytes, expected {N}"),
    })
}

/// Little-endian reads at constant offsets of a fixed-size record (the offsets are constants
/// inside the record, so the slices cannot be out of bounds).
macro_rules! le {
    ($b:expr, $t:ty, $off:expr) => {{
        const W: usize = std::mem::size_of::<$t>();
        let mut a = [0u8; W];
        a.copy_from_slice(&$b[$off..$off + W]);
        <$t>::from_le_bytes(a)
    }};
}

macro_rules! put {
    ($b:expr, $off:expr, $v:expr) => {{
        let bytes = $v.to_le_bytes();
        $b[$off..$off + bytes.len()].copy_from_slice(&bytes);
    }};
}

fn read_str(b: &[u8], field: &'static str) -> Result<String, RecordError> {
    let mut units: Vec<u32> = b
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    // numpy strips trailing NULs only.
    while units.last() == Some(&0) {
        units.pop();
    }
    units
        .into_iter()
        .map(|u| {
            char::from_u32(u).ok_or_else(|| RecordError {
                field,
                problem: format!("invalid UTF-32 code point {u:#x}"),
            })
        })
        .collect()
}

fn write_str(out: &mut [u8], s: &str, field: &'static str) -> Result<(), RecordError> {
    let n = s.chars().count();
    if n > STRING_CHARS {
        return Err(RecordError {
            field,
            problem: format!("{s:?} has {n} characters, at most {STRING_CHARS} fit"),
        });
    }
    if s.contains('\0') {
        return Err(RecordError {
            field,
            problem: format!("{s:?} contains a NUL character, which the format cannot keep"),
        });
    }
    out.fill(0);
    for (c, dst) in s.chars().zip(out.chunks_exact_mut(4)) {
        dst.copy_from_slice(&(c as u32).to_le_bytes());
    }
    Ok(())
}

const fn f(name: &'static str, dtype: &'static str, shape: &'static [u64]) -> FieldSpec {
    FieldSpec { name, dtype, shape }
}

impl Record for SceneRecord {
    const ARRAY: &'static str = "scenes";
    const SIZE: usize = 96;
    const FIELDS: &'static [FieldSpec] = &[
        f("frame_index_interval", "<i8", &[2]),
        f("host", "<U16", &[]),
        f("start_time", "<i8", &[]),
        f("end_time", "<i8", &[]),
    ];

    fn decode(bytes: &[u8]) -> Result<Self, RecordError> {
        let b = fixed::<96>(bytes, "scene")?;
        Ok(Self {
            frame_index_interval: [le!(b, i64, 0), le!(b, i64, 8)],
            host: read_str(&b[16..80], "host")?,
            start_time: le!(b, i64, 80),
            end_time: le!(b, i64, 88),
        })
    }

    fn encode(&self, out: &mut [u8]) -> Result<(), RecordError> {
        let b = fixed_mut::<96>(out, "scene")?;
        put!(b, 0, self.frame_index_interval[0]);
        put!(b, 8, self.frame_index_interval[1]);
        write_str(&mut b[16..80], &self.host, "host")?;
        put!(b, 80, self.start_time);
        put!(b, 88, self.end_time);
        Ok(())
    }
}

impl Record for FrameRecord {
    const ARRAY: &'static str = "frames";
    const SIZE: usize = 136;
    const FIELDS: &'static [FieldSpec] = &[
        f("timestamp", "<i8", &[]),
        f("agent_index_interval", "<i8", &[2]),
        f("traffic_light_faces_index_interval", "<i8", &[2]),
        f("ego_translation", "<f8", &[3]),
        f("ego_rotation", "<f8", &[3, 3]),
    ];

    fn decode(bytes: &[u8]) -> Result<Self, RecordError> {
        let b = fixed::<136>(bytes, "frame")?;
        let mut rot = [[0.0; 3]; 3];
        for (r, row) in rot.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = le!(b, f64, 64 + 8 * (3 * r + c));
            }
        }
        Ok(Self {
            timestamp: le!(b, i64, 0),
            agent_index_interval: [le!(b, i64, 8), le!(b, i64, 16)],
            traffic_light_faces_index_interval: [le!(b, i64, 24), le!(b, i64, 32)],
            ego_translation: [le!(b, f64, 40), le!(b, f64, 48), le!(b, f64, 56)],
            ego_rotation: rot,
        })
    }

    fn encode(&self, out: &mut [u8]) -> Result<(), RecordError> {
        let b = fixed_mut::<136>(out, "frame")?;
        put!(b, 0, self.timestamp);
        put!(b, 8, self.agent_index_interval[0]);
        put!(b, 16, self.agent_index_interval[1]);
        put!(b, 24, self.traffic_light_faces_index_interval[0]);
        put!(b, 32, self.traffic_light_faces_index_interval[1]);
        for (k, v) in self.ego_translation.iter().enumerate() {
            put!(b, 40 + 8 * k, v);
        }
        for (r, row) in self.ego_rotation.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                put!(b, 64 + 8 * (3 * r + c), v);
            }
        }
        Ok(())
    }
}

impl Record for AgentRecord {
    const ARRAY: &'static str = "agents";
    const SIZE: usize = 116;
    const FIELDS: &'static [FieldSpec] = &[
        f("centroid", "<f8", &[2]),
        f("extent", "<f4", &[3]),
        f("yaw", "<f4", &[]),
        f("velocity", "<f4", &[2]),
        f("track_id", "<u8", &[]),
        f("label_probabilities", "<f4", &[NUM_LABELS as u64]),
    ];

    fn decode(bytes: &[u8]) -> Result<Self, RecordError> {
        let b = fixed::<116>(bytes, "agent")?;
        let mut labels = [0f32; NUM_LABELS];
        for (k, v) in labels.iter_mut().enumerate() {
            *v = le!(b, f32, 48 + 4 * k);
        }
        Ok(Self {
            centroid: [le!(b, f64, 0), le!(b, f64, 8)],
            extent: [le!(b, f32, 16), le!(b, f32, 20), le!(b, f32, 24)],
            yaw: le!(b, f32, 28),
            velocity: [le!(b, f32, 32), le!(b, f32, 36)],
            track_id: le!(b, u64, 40),
            label_probabilities: labels,
        })
    }

    fn encode(&self, out: &mut [u8]) -> Result<(), RecordError> {
        let b = fixed_mut::<116>(out, "agent")?;
        put!(b, 0, self.centroid[0]);
        put!(b, 8, self.centroid[1]);
        for (k, v) in self.extent.iter().enumerate() {
            put!(b, 16 + 4 * k, v);
        }
        put!(b, 28, self.yaw);
        put!(b, 32, self.velocity[0]);
        put!(b, 36, self.velocity[1]);
        put!(b, 40, self.track_id);
        for (k, v) in self.label_probabilities.iter().enumerate() {
            put!(b, 48 + 4 * k, v);
        }
        Ok(())
    }
}

impl Record for TrafficLightFaceRecord {
    const ARRAY: &'static str = "traffic_light_faces";
    const SIZE: usize = 140;
    const FIELDS: &'static [FieldSpec] = &[
        f("face_id", "<U16", &[]),
        f("traffic_light_id", "<U16", &[]),
        f("traffic_light_face_status", "<f4", &[3]),
    ];

    fn decode(bytes: &[u8]) -> Result<Self, RecordError> {
        let b = fixed::<140>(bytes, "traffic light face")?;
        Ok(Self {
            face_id: read_str(&b[0..64], "face_id")?,
            traffic_light_id: read_str(&b[64..128], "traffic_light_id")?,
            traffic_light_face_status: [le!(b, f32, 128), le!(b, f32, 132), le!(b, f32, 136)],
        })
    }

    fn encode(&self, out: &mut [u8]) -> Result<(), RecordError> {
        let b = fixed_mut::<140>(out, "traffic light face")?;
        write_str(&mut b[0..64], &self.face_id, "face_id")?;
        write_str(&mut b[64..128], &self.traffic_light_id, "traffic_light_id")?;
        for (k, v) in self.traffic_light_face_status.iter().enumerate() {
            put!(b, 128 + 4 * k, v);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout_size(fields: &[FieldSpec]) -> usize {
        fields.iter().map(FieldSpec::size).sum()
    }

    #[test]
    fn dtype_descriptors_add_up_to_record_sizes() {
        assert_eq!(layout_size(SceneRecord::FIELDS), SceneRecord::SIZE);
        assert_eq!(layout_size(FrameRecord::FIELDS), FrameRecord::SIZE);
        assert_eq!(layout_size(AgentRecord::FIELDS), AgentRecord::SIZE);
        assert_eq!(
            layout_size(TrafficLightFaceRecord::FIELDS),
            TrafficLightFaceRecord::SIZE
        );
    }

    #[test]
    fn agent_fields_sit_at_documented_offsets() {
        let a = AgentRecord {
            centroid: [1.5, -2.25],
            extent: [4.0, 2.0, 1.5],
            yaw: 0.5,
            velocity: [3.0, -1.0],
            track_id: 0x0102_0304_0506_0708,
            label_probabilities: std::array::from_fn(|k| k as f32 / 100.0),
        };
        let mut b = [0u8; 116];
        a.encode(&mut b).expect("encode");
        assert_eq!(&b[8..16], &(-2.25f64).to_le_bytes());
        assert_eq!(&b[28..32], &0.5f32.to_le_bytes());
        assert_eq!(&b[40..48], &0x0102_0304_0506_0708u64.to_le_bytes());
        assert_eq!(&b[112..116], &0.16f32.to_le_bytes());
        assert_eq!(AgentRecord::decode(&b).expect("decode"), a);
        assert!(AgentRecord::decode(&b[..115]).is_err());
    }

    #[test]
    fn strings_are_utf32_nul_padded() {
        let t = TrafficLightFaceRecord {
            face_id: "/ggAé".into(),
            traffic_light_id: "x".repeat(16),
            traffic_light_face_status: [1.0, 0.0, 0.0],
        };
        let mut b = [0u8; 140];
        t.encode(&mut b).expect("encode");
        assert_eq!(&b[16..20], &0xe9u32.to_le_bytes());
        assert_eq!(&b[20..64], &[0u8; 44]);
        assert_eq!(TrafficLightFaceRecord::decode(&b).expect("decode"), t);

        let long = TrafficLightFaceRecord {
            face_id: "x".repeat(17),
            ..t.clone()
        };
        let err = long.encode(&mut b).expect_err("too long");
        assert_eq!(err.field, "face_id");
        let nul = TrafficLightFaceRecord {
            traffic_light_id: "a\0b".into(),
            ..t
        };
        assert_eq!(
            nul.encode(&mut b).expect_err("nul").field,
            "traffic_light_id"
        );

        // A lone surrogate is not a char.
        b[0..4].copy_from_slice(&0xd800u32.to_le_bytes());
        assert_eq!(
            TrafficLightFaceRecord::decode(&b)
                .expect_err("surrogate")
                .field,
            "face_id"
        );
    }
}
