//! `.zarray` (structured dtypes of the four record types), `.zgroup` and `.zattrs` parsing,
//! and metadata write-then-parse round trips (`drfsearch_sim::fuzzing::zarr_meta`).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    drfsearch_sim::fuzzing::zarr_meta(data);
});
