//! The codec every generated client and server of this crate uses: prost's, except that bytes
//! that are not a valid encoding of the expected message are `InvalidArgument` (the sender's
//! fault, said in so many words) rather than tonic's default `Internal`, which would tell an
//! operator the coordinator is broken whenever anyone sends it garbage.
//!
//! And two messages are looked at before prost decodes them: a `SubmitBatchRequest`'s inline
//! agents are counted on the wire ([`count_nested`], no allocation), and a request with more
//! than [`MAX_REQUEST_AGENTS`] is refused; a `CompleteShardRequest`'s results, series and events
//! likewise against [`MAX_REPORT_MESSAGES`]. An agent with every field unset is two bytes on the
//! wire and some seventy in memory once decoded, so without this count a 64 MiB request would
//! make the server allocate gigabytes before any validation of its own could run.
//!
//! A large message (from [`BLOCKING_DECODE_BYTES`]) is decoded inside
//! [`tokio::task::block_in_place`]: decoding a few megabytes takes a runtime thread for tens of
//! milliseconds, and on a multi-thread runtime the thread's other tasks (a worker's poll behind
//! a client's big submission) move to another thread meanwhile instead of waiting for it.

use std::any::TypeId;
use std::marker::PhantomData;

use prost::Message;
use tonic::Status;
use tonic::codec::{BufferSettings, DecodeBuf};
use tonic_prost::ProstEncoder;

/// prost encoding and decoding with malformed input mapped to `InvalidArgument`.
pub struct Codec<T, U>(PhantomData<fn(T) -> U>);

impl<T, U> Default for Codec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> std::fmt::Debug for Codec<T, U> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Codec")
    }
}

impl<T, U> tonic::codec::Codec for Codec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = Decoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::new(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        Decoder(PhantomData)
    }
}

/// prost decoding; a malformed message is `InvalidArgument`.
pub struct Decoder<U>(PhantomData<fn() -> U>);

impl<U> std::fmt::Debug for Decoder<U> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Decoder")
    }
}

/// Most agent observations (over every frame of every inline scene) one `SubmitBatchRequest` may
/// carry: checked on the wire before the message is decoded. The coordinator's own limit
/// (`max_agents_per_batch`) is at most this.
pub const MAX_REQUEST_AGENTS: u64 = 4_000_000;

/// `SubmitBatchRequest.scenes[].inline.frames[].agents`, by field number.
const INLINE_AGENTS: [u32; 4] = [1, 2, 4, 5];

/// Most nested messages one `CompleteShardRequest` may carry (results, kept series and the
/// collisions, failures and contacts inside them): a shard has at most 2^20 combinations (M is at
/// most 20). Checked on the wire before the message is decoded, as the agents of a submission
/// are: an empty result is two bytes on the wire and hundreds in memory once decoded.
pub const MAX_REPORT_MESSAGES: u64 = 1 << 20;

/// The repeated message fields of a `CompleteShardRequest` counted against
/// [`MAX_REPORT_MESSAGES`], by field number: `results.results[]` and `results.columns.series[]`,
/// and each one's `metrics` / `series` `collisions`, `failures` and `contacts`.
const REPORT_MESSAGES: [&[u32]; 8] = [
    &[4, 1],
    &[4, 1, 4, 2],
    &[4, 1, 4, 6],
    &[4, 1, 4, 12],
    &[4, 3, 14],
    &[4, 3, 14, 2, 2],
    &[4, 3, 14, 2, 6],
    &[4, 3, 14, 2, 12],
];

fn varint(b: &mut &[u8]) -> Option<u64> {
    let mut v = 0u64;
    for i in 0..10 {
        let (&byte, rest) = b.split_first()?;
        *b = rest;
        v |= u64::from(byte & 0x7f) << (7 * i);
        if byte < 0x80 {
            return Some(v);
        }
    }
    None
}

/// How many elements the nested repeated message field `path` (field numbers, outermost first)
/// has in the encoded message `buf`, counted without decoding anything; `None` when the bytes
/// are not well-formed protobuf (prost would refuse them too). Every field prost would skip
/// is skipped the same way, groups included, so nothing prost decodes goes uncounted.
pub fn count_nested(mut buf: &[u8], path: &[u32]) -> Option<u64> {
    let (&field, deeper) = path.split_first()?;
    let mut n = 0u64;
    while !buf.is_empty() {
        let key = varint(&mut buf)?;
        if key & 7 == 2 {
            let len = usize::try_from(varint(&mut buf)?).ok()?;
            let inner = buf.get(..len)?;
            buf = buf.get(len..)?;
            if key >> 3 == u64::from(field) {
                n += if deeper.is_empty() {
                    1
                } else {
                    count_nested(inner, deeper)?
                };
            }
        } else {
            skip(&mut buf, key, 0)?;
        }
    }
    Some(n)
}

/// Deepest nesting of groups [`skip`] follows (prost refuses anything nested deeper than 100
/// messages and groups together).
const MAX_GROUP_DEPTH: u32 = 100;

/// Moves `buf` past the value of the field whose key was just read, as prost's `skip_field`
/// does: a group through its matching end. `None`: not well-formed (an end without its start,
/// a group never ended, a wire type that does not exist, a truncated value).
fn skip(buf: &mut &[u8], key: u64, depth: u32) -> Option<()> {
    match key & 7 {
        0 => varint(buf).map(drop),
        1 => buf.get(8..).map(|rest| *buf = rest),
        2 => {
            let len = usize::try_from(varint(buf)?).ok()?;
            buf.get(len..).map(|rest| *buf = rest)
        }
        3 if depth < MAX_GROUP_DEPTH => loop {
            let inner = varint(buf)?;
            if inner & 7 == 4 {
                return (inner >> 3 == key >> 3).then_some(());
            }
            skip(buf, inner, depth + 1)?;
        },
        5 => buf.get(4..).map(|rest| *buf = rest),
        _ => None,
    }
}

/// Messages from this size on are decoded off the runtime's scheduling (see the module doc).
pub const BLOCKING_DECODE_BYTES: usize = 256 << 10;

/// Runs `f` in `block_in_place` when the message is large and this is a multi-thread runtime's
/// thread (elsewhere, as on a current-thread runtime, `block_in_place` is not allowed: `f` runs
/// as is).
fn off_runtime<R>(bytes: usize, f: impl FnOnce() -> R) -> R {
    use tokio::runtime::{Handle, RuntimeFlavor};
    let multi_thread =
        || Handle::try_current().is_ok_and(|h| h.runtime_flavor() == RuntimeFlavor::MultiThread);
    if bytes >= BLOCKING_DECODE_BYTES && multi_thread() {
        tokio::task::block_in_place(f)
    } else {
        f()
    }
}

impl<U: Message + Default + 'static> tonic::codec::Decoder for Decoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let bytes = prost::bytes::Buf::remaining(buf);
        off_runtime(bytes, || decode(buf))
    }
}

/// The wire-level checks of a `SubmitBatchRequest` and a `CompleteShardRequest`, then prost.
fn decode<U: Message + Default + 'static>(buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
    use prost::bytes::Buf;
    let bytes = buf.chunk();
    if bytes.len() == buf.remaining() {
        wire_check::<U>(bytes)?;
    }
    U::decode(buf)
        .map(Some)
        .map_err(|e| Status::invalid_argument(format!("the message is not valid protobuf: {e}")))
}

/// What a message of type `U` may hold, counted in its encoded bytes before prost decodes it.
/// Bytes that cannot be counted cannot be decoded either: refused here, never left to prost.
fn wire_check<U: 'static>(bytes: &[u8]) -> Result<(), Status> {
    // The fields counted, their limit, and how the refusal names them.
    let (paths, limit, field, counted, unit): (&[&[u32]], u64, &str, &str, &str) =
        if TypeId::of::<U>() == TypeId::of::<crate::v1::SubmitBatchRequest>() {
            (
                &[&INLINE_AGENTS],
                MAX_REQUEST_AGENTS,
                "scenes[].inline.frames[].agents",
                "agent observations",
                "request",
            )
        } else if TypeId::of::<U>() == TypeId::of::<crate::v1::CompleteShardRequest>() {
            (
                &REPORT_MESSAGES,
                MAX_REPORT_MESSAGES,
                "results",
                "results, series and events",
                "report",
            )
        } else {
            return Ok(());
        };
    let mut n = 0u64;
    for path in paths {
        n += count_nested(bytes, path).ok_or_else(|| {
            Status::invalid_argument("the message is not valid protobuf (checked before decoding)")
        })?;
    }
    if n > limit {
        return Err(Status::invalid_argument(format!(
            "{field}: {n} {counted}, above the limit of {limit} per {unit} (checked before \
             decoding)"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::v1 as pb;

    #[test]
    fn inline_agents_are_counted_on_the_wire_as_prost_decodes_them() {
        let frame = |agents: usize| pb::LoggedFrame {
            agents: vec![pb::AgentState::default(); agents],
            ego: Some(pb::Pose2::default()),
            ..Default::default()
        };
        let req = pb::SubmitBatchRequest {
            scenes: vec![
                pb::SceneInput {
                    source: Some(pb::scene_input::Source::Inline(pb::Scenario {
                        frames: vec![frame(3), frame(0), frame(5)],
                        steps: 2,
                        ..Default::default()
                    })),
                    combinations: vec![1, 2],
                    ..Default::default()
                },
                pb::SceneInput {
                    source: Some(pb::scene_input::Source::Dataset(pb::DatasetSceneRef {
                        dataset_path: "a.zarr".into(),
                        ..Default::default()
                    })),
                    ..Default::default()
                },
                pb::SceneInput {
                    source: Some(pb::scene_input::Source::Inline(pb::Scenario {
                        frames: vec![frame(7)],
                        ..Default::default()
                    })),
                    ..Default::default()
                },
            ],
            label: "x".into(),
            ..Default::default()
        };
        let bytes = req.encode_to_vec();
        assert_eq!(count_nested(&bytes, &INLINE_AGENTS), Some(15));
        assert_eq!(count_nested(&bytes, &[1]), Some(3));
        assert_eq!(
            count_nested(&bytes[..bytes.len() - 1], &INLINE_AGENTS),
            None
        );
    }

    #[test]
    fn a_reports_results_series_and_events_are_counted_before_decoding() {
        let metrics = pb::Metrics {
            collisions: vec![pb::CollisionEvent::default(); 2],
            failures: vec![pb::Failure::default()],
            ..Default::default()
        };
        let report = |results: usize, series: usize| pb::CompleteShardRequest {
            outcome: Some(pb::complete_shard_request::Outcome::Results(
                pb::ShardResults {
                    results: vec![
                        pb::CombinationResult {
                            metrics: Some(metrics.clone()),
                            ..Default::default()
                        };
                        results
                    ],
                    columns: Some(pb::ShardColumns {
                        series: vec![
                            pb::CombinationSeries {
                                series: Some(pb::Metrics {
                                    contacts: vec![pb::Contact::default()],
                                    ..Default::default()
                                }),
                                ..Default::default()
                            };
                            series
                        ],
                        ..Default::default()
                    }),
                    ..Default::default()
                },
            )),
            ..Default::default()
        };
        let bytes = report(3, 2).encode_to_vec();
        let counted: u64 = REPORT_MESSAGES
            .iter()
            .map(|p| count_nested(&bytes, p).expect("well-formed"))
            .sum();
        assert_eq!(counted, 3 * (1 + 2 + 1) + 2 * (1 + 1));
        assert!(wire_check::<pb::CompleteShardRequest>(&bytes).is_ok());
        // One empty result more than the limit: two bytes each on the wire, refused unread.
        let many = pb::CompleteShardRequest {
            outcome: Some(pb::complete_shard_request::Outcome::Results(
                pb::ShardResults {
                    results: vec![
                        pb::CombinationResult::default();
                        MAX_REPORT_MESSAGES as usize + 1
                    ],
                    ..Default::default()
                },
            )),
            ..Default::default()
        }
        .encode_to_vec();
        let e = wire_check::<pb::CompleteShardRequest>(&many).expect_err("over the limit");
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("1048577 results"), "{}", e.message());
        // Other messages are not counted.
        assert!(wire_check::<pb::PollWorkRequest>(&many).is_ok());
    }

    /// Bytes prost accepts that no generated encoder writes: unknown fields of group wire
    /// type (prost skips them, nested groups too), at the top level and inside the frames.
    /// The count still sees every agent prost decodes.
    #[test]
    fn unknown_groups_do_not_hide_agents_from_the_count() {
        use prost::encoding::{WireType, encode_key, encode_varint};
        let group = |field: u32, inner: &[u8], out: &mut Vec<u8>| {
            encode_key(field, WireType::StartGroup, out);
            out.extend_from_slice(inner);
            encode_key(field, WireType::EndGroup, out);
        };
        let delimited = |field: u32, body: &[u8], out: &mut Vec<u8>| {
            encode_key(field, WireType::LengthDelimited, out);
            encode_varint(body.len() as u64, out);
            out.extend_from_slice(body);
        };
        // A group holding a varint, a fixed64, bytes and a nested group.
        let mut nested = Vec::new();
        group(7, &[], &mut nested);
        let mut inner = vec![0x08, 0x96, 0x01, 0x11, 0, 0, 0, 0, 0, 0, 0, 0];
        delimited(3, b"abc", &mut inner);
        inner.extend_from_slice(&nested);
        let mut frame = pb::LoggedFrame {
            agents: vec![pb::AgentState::default(); 4],
            ..Default::default()
        }
        .encode_to_vec();
        group(900, &inner, &mut frame);
        let mut scenario = Vec::new();
        delimited(4, &frame, &mut scenario);
        delimited(4, &frame, &mut scenario);
        let mut scene = Vec::new();
        delimited(2, &scenario, &mut scene);
        let mut bytes = Vec::new();
        group(1000, &inner, &mut bytes);
        delimited(1, &scene, &mut bytes);
        group(1000, &[], &mut bytes);
        let decoded = pb::SubmitBatchRequest::decode(&bytes[..]).expect("prost accepts it");
        let agents: usize = decoded
            .scenes
            .iter()
            .filter_map(|s| match &s.source {
                Some(pb::scene_input::Source::Inline(sc)) => Some(&sc.frames),
                _ => None,
            })
            .flatten()
            .map(|f| f.agents.len())
            .sum();
        assert_eq!(agents, 8);
        assert_eq!(count_nested(&bytes, &INLINE_AGENTS), Some(8));
        // An end without its start, or a start never ended: prost refuses, and so does the count.
        for bad in [vec![0x7c], vec![0x7b, 0x08, 0x01]] {
            assert!(pb::SubmitBatchRequest::decode(&bad[..]).is_err());
            assert_eq!(count_nested(&bad, &INLINE_AGENTS), None);
        }
    }
}
