//! The blosc-1 decoder on arbitrary frames, and encode-then-decode round trips
//! (`drfsearch_sim::fuzzing::{blosc_decode, blosc_round_trip}`).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    drfsearch_sim::fuzzing::blosc_decode(data);
    drfsearch_sim::fuzzing::blosc_round_trip(data);
});
