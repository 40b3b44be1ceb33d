//! Checkpoint manifests: parsing, the checks before weights are read, JSON round trips, and
//! a manifest with weights loaded as a worker loads a policy
//! (`drfsearch_worker::fuzzing::policy_load`).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    drfsearch_worker::fuzzing::policy_load(data);
});
