//! The wire contract of drfsearch (package `drfsearch.v1`).
//!
//! This crate will own the `.proto` files and the tonic/prost code generated from them with a
//! pure-Rust protobuf compiler. It is deliberately independent of the domain crate (`sim`): the
//! services convert between wire and domain types at their edges.
