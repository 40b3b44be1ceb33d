//! Conversions between wire (prost) types and domain (`drfsearch-sim`) types, at the edge.
//!
//! Decoding from the wire validates as it goes and reports every bad field with its dotted
//! path, so one rejected request lists all of its mistakes; encoding never fails.

pub mod results;
pub mod scenario;
pub mod settings;

use crate::error::FieldViolation;

/// Collects field violations under a path prefix.
#[derive(Debug, Default)]
pub struct Violations(pub Vec<FieldViolation>);

impl Violations {
    pub fn push(&mut self, field: impl Into<String>, description: impl Into<String>) {
        self.0.push(FieldViolation::new(field, description));
    }

    /// Adds a violation when `v` is not finite; returns whether it was.
    pub fn finite(&mut self, field: impl FnOnce() -> String, v: f64) -> bool {
        if v.is_finite() {
            true
        } else {
            self.push(field(), format!("must be finite, got {v}"));
            false
        }
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}
