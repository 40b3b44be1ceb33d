//! Every wire-to-domain conversion (`drfsearch_proto::fuzzing::wire`), the coordinator's
//! request validation (`drfsearch_coordinator::fuzzing::requests`) and the worker's lease
//! decoding (`drfsearch_worker::fuzzing::lease`), all on the same bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    drfsearch_proto::fuzzing::wire(data);
    drfsearch_coordinator::fuzzing::requests(data);
    drfsearch_worker::fuzzing::lease(data);
});
