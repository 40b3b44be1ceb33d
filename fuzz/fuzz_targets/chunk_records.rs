//! Chunk files (raw and blosc) to records, records back to bytes, and records to a scene
//! (`drfsearch_sim::fuzzing::chunk_records`).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    drfsearch_sim::fuzzing::chunk_records(data);
});
