//! The wire contract of drfsearch (package `drfsearch.v1`).
//!
//! This crate owns the `.proto` files under `proto/drfsearch/v1/` and the tonic/prost code
//! generated from them at build time with protox (a pure-Rust protobuf compiler, so no system
//! `protoc` is needed), and the one set of conversions between those messages and the domain
//! types of `drfsearch-sim` ([`convert`]). It depends on `sim` and on nothing of the
//! coordinator or the worker, so both ends decode and encode identically without linking each
//! other; the domain crate knows nothing of the wire.
//!
//! - [`v1`]: messages, the `SearchService` and `WorkService` clients and servers;
//! - [`convert`]: `From`/`TryFrom` between wire and domain types, field-level [`convert::Violations`];
//! - [`health`]: the gRPC health probe behind `drfsearch health`;
//! - [`codec`]: prost's codec with malformed messages answered `InvalidArgument`;
//! - [`client`]: how clients connect: the bearer token on every call, TLS for `https://` URLs;
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptors, for gRPC reflection;
//! - [`PROTOCOL_VERSION`]: the worker protocol version checked at registration;
//! - [`MAX_STEPS`]: the most steps a reported result may have;
//! - [`MAX_CACHED_SCENES`]: the longest `cached_scenes` list a poll may send;
//! - [`MAX_MESSAGE_BYTES`]: the default gRPC message size limit of both ends.

pub mod client;
pub mod codec;
pub mod convert;
#[cfg(feature = "clap")]
pub mod flags;
#[cfg(any(test, feature = "fuzzing"))]
#[doc(hidden)]
pub mod fuzzing;
pub mod health;

/// The generated code of package `drfsearch.v1`.
#[allow(missing_debug_implementations, clippy::all, clippy::unwrap_used)]
pub mod v1 {
    tonic::include_proto!("drfsearch.v1");
}

/// The encoded `FileDescriptorSet` of every drfsearch `.proto` file (with imports), for
/// `tonic-reflection`.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/drfsearch_descriptor.bin"));

/// The worker protocol version this contract defines (2: calls naming a worker carry its
/// registration's secret). A worker registering with another version
/// is refused with `FailedPrecondition`; bump it on any incompatible change to `WorkService`.
pub const PROTOCOL_VERSION: u32 = 2;

/// Largest gRPC message the drfsearch binaries send and accept by default (64 MiB): shard
/// results with every per-frame series, inline windows, published policy weights. Both ends
/// must agree, so it lives with the contract; the coordinator's `max_message_bytes` can change
/// its side.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Most simulated steps a combination's metrics may report (over 16 minutes at 10 Hz; a Lyft
/// scene is 25 s). Decoding refuses more before allocating anything per step, so a message of a
/// few bytes cannot make the coordinator allocate state for billions of steps; the
/// coordinator's `max_steps` is at most this.
pub const MAX_STEPS: u32 = 10_000;

/// Most scenes one `PollWorkRequest` may list in `cached_scenes`.
pub const MAX_CACHED_SCENES: usize = 256;

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn descriptor_set_names_both_services() {
        let set = prost_types::FileDescriptorSet::decode(FILE_DESCRIPTOR_SET).expect("decode");
        let fds: Vec<String> = set
            .file
            .iter()
            .flat_map(|f| {
                f.service
                    .iter()
                    .map(move |s| format!("{}.{}", f.package(), s.name()))
            })
            .collect();
        assert!(
            fds.contains(&"drfsearch.v1.SearchService".to_string()),
            "{fds:?}"
        );
        assert!(
            fds.contains(&"drfsearch.v1.WorkService".to_string()),
            "{fds:?}"
        );
    }

    #[test]
    fn messages_round_trip() {
        let lease = v1::ShardLease {
            shard_id: "s".into(),
            combination_start: 4,
            combination_end: 8,
            agent_track_ids: vec![3, 1],
            ..Default::default()
        };
        let back = v1::ShardLease::decode(lease.encode_to_vec().as_slice()).expect("decode");
        assert_eq!(back, lease);
    }

    /// `ShardLease.scenario` as it was declared before it became `bytes`: a message field.
    #[derive(Clone, PartialEq, prost::Message)]
    struct MessageWindowLease {
        #[prost(string, tag = "1")]
        shard_id: String,
        #[prost(message, optional, tag = "6")]
        scenario: Option<v1::Scenario>,
    }

    #[test]
    fn a_window_sent_as_bytes_is_read_as_the_message_and_the_other_way_round() {
        let window = v1::Scenario {
            scene_index: 3,
            origin: 1,
            steps: 2,
            frames: vec![
                v1::LoggedFrame {
                    frame_index: 7,
                    agents: vec![v1::AgentState {
                        track_id: 9,
                        x: 1.5,
                        ..Default::default()
                    }],
                    ..Default::default()
                };
                4
            ],
        };
        let lease = v1::ShardLease {
            shard_id: "s".into(),
            scenario: Some(window.encode_to_vec().into()),
            ..Default::default()
        };
        // A worker that declares the window a message reads the coordinator's bytes as it...
        let old = MessageWindowLease::decode(lease.encode_to_vec().as_slice()).expect("decode");
        assert_eq!(old.scenario.as_ref(), Some(&window));
        // ...and a lease from a coordinator that sends the message is read as its encoding.
        let new = v1::ShardLease::decode(old.encode_to_vec().as_slice()).expect("decode");
        assert_eq!(new, lease);
    }
}
