//! Properties of the wire-to-domain conversions on arbitrary bytes, shared by the cargo-fuzz
//! target `wire_convert` (`fuzz/`, nightly) and the bounded proptest tests of this crate
//! (`convert::tests_fuzz`), so both check the same thing.
//!
//! The bytes are decoded (prost) as each message the conversions take; a conversion returns
//! its value or field violations, never panics, and a value that converts encodes back (`From`)
//! to a message that converts to the same value, bit for bit.
//!
//! Not a public API: hidden from the docs, only for `fuzz/` and tests.

use drfsearch_sim::drf::DrfParams;
use drfsearch_sim::metrics::{Metrics, MetricsConfig};
use drfsearch_sim::scenario::Scenario;
use drfsearch_sim::search::CombinationResult;
use prost::Message;

use crate::convert::Violations;
use crate::convert::params::{apply_overrides, window_config};
use crate::v1 as pb;

/// Every violation names a field (or the message itself) and says what is wrong.
fn described(v: &Violations) {
    assert!(!v.is_empty(), "an error without violations");
    for f in &v.0 {
        assert!(!f.description.is_empty(), "violation of {} says nothing", f.field);
    }
    let _ = v.to_string();
}

/// `pb::Scenario` -> `Scenario` -> `pb::Scenario`: the same message, bit for bit.
pub fn scenario(data: &[u8]) {
    let Ok(m) = pb::Scenario::decode(data) else {
        return;
    };
    match Scenario::try_from(&m) {
        Ok(s) => {
            let back = pb::Scenario::from(&s);
            assert_eq!(back.encode_to_vec(), m.encode_to_vec(), "scenario round trip");
        }
        Err(v) => described(&v),
    }
}

/// `pb::CombinationResult` -> `CombinationResult` -> wire -> the same value (compared as
/// encoded bytes, so that floats compare bit for bit).
pub fn combination_result(data: &[u8]) {
    let Ok(m) = pb::CombinationResult::decode(data) else {
        return;
    };
    match CombinationResult::try_from(&m) {
        Ok(r) => {
            let wire = pb::CombinationResult::from(&r);
            let again = CombinationResult::try_from(&wire).expect("an encoded result decodes");
            assert_eq!(
                pb::CombinationResult::from(&again).encode_to_vec(),
                wire.encode_to_vec(),
                "result round trip"
            );
            assert_eq!(again.metrics.collisions.len(), again.metrics.steps + 1);
        }
        Err(v) => described(&v),
    }
    if let Some(metrics) = &m.metrics
        && let Err(v) = Metrics::try_from(metrics)
    {
        described(&v);
    }
}

/// DRF parameters (a lease's, or a request's overrides over defaults) and validator
/// thresholds: decode, encode, decode again to the same values.
pub fn params(data: &[u8]) {
    if let Ok(m) = pb::DrfParams::decode(data) {
        let mut p = DrfParams::default();
        let _ = apply_overrides(&mut p, &m);
        match DrfParams::try_from(&m) {
            Ok(p) => {
                let wire = pb::DrfParams::from(&p);
                let again = DrfParams::try_from(&wire).expect("encoded parameters decode");
                assert_eq!(
                    pb::DrfParams::from(&again).encode_to_vec(),
                    wire.encode_to_vec(),
                    "DRF parameters round trip"
                );
            }
            Err(v) => described(&v),
        }
    }
    if let Ok(m) = pb::MetricsConfig::decode(data) {
        match MetricsConfig::try_from(&m) {
            Ok(c) => {
                let wire = pb::MetricsConfig::from(&c);
                let again = MetricsConfig::try_from(&wire).expect("encoded thresholds decode");
                assert_eq!(again, c, "validator thresholds round trip");
            }
            Err(v) => described(&v),
        }
    }
    if let Ok(s) = pb::SearchSettings::decode(data) {
        let _ = window_config(Some(&s));
    }
}

/// Every wire-to-domain conversion of this crate on the same bytes.
pub fn wire(data: &[u8]) {
    scenario(data);
    combination_result(data);
    params(data);
}
