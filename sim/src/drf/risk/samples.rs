//! The quadrature nodes of a set of boxes kept as (s, g) pairs, so that the risk can be
//! re-evaluated for any look-ahead and height without recomputing the field.
//!
//! Apart from [`super::box_risk`] because its buffers are reused across steps by the agents'
//! controllers and the closed-form speed ([`crate::drf::speed`]), which own them.

use crate::drf::field::Field;
use crate::geometry::OrientedBox;

use super::nodes::{BoxInField, for_each_node, for_each_node_at};

/// The quadrature nodes of a set of boxes, kept so that the risk can be re-evaluated for any
/// look-ahead and height without recomputing the field. Reuse one value to avoid allocating.
#[derive(Debug, Clone, Default)]
pub struct RiskSamples {
    /// Arc lengths s of the nodes.
    pub(crate) s: Vec<f64>,
    /// Cost x weight x lateral Gaussian of the nodes.
    pub(crate) g: Vec<f64>,
    /// Scratch for the closed-form inverse.
    pub(crate) scratch: Vec<(f64, f64)>,
}

impl RiskSamples {
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets all samples, keeping the buffers.
    pub fn clear(&mut self) {
        self.s.clear();
        self.g.clear();
    }

    /// Number of nodes kept.
    pub fn len(&self) -> usize {
        self.s.len()
    }

    pub fn is_empty(&self) -> bool {
        self.s.is_empty()
    }

    /// Adds the nodes of box `b` for look-aheads in `[d_min, d_max]` (the rule is chosen for
    /// that window; nodes beyond `d_max` are dropped).
    pub fn add_box(&mut self, field: &Field, b: &OrientedBox, d_min: f64, d_max: f64, cost: f64) {
        for_each_node(field, b, d_min, d_max, |s, g| {
            self.s.push(s);
            self.g.push(cost * g);
        });
    }

    /// [`RiskSamples::add_box`] with the box's centre already located.
    pub(crate) fn add_box_at(
        &mut self,
        field: &Field,
        b: &OrientedBox,
        at: &BoxInField,
        (d_min, d_max): (f64, f64),
        cost: f64,
    ) {
        for_each_node_at(field, b, at, d_min, d_max, |s, g| {
            self.s.push(s);
            self.g.push(cost * g);
        });
    }

    /// Risk for look-ahead `d_la` and height `p` (exact for these samples; valid for `d_la` up
    /// to the `d_max` the samples were gathered with).
    pub fn risk(&self, d_la: f64, p: f64) -> f64 {
        let mut acc = 0.0;
        for (&s, &g) in self.s.iter().zip(&self.g) {
            let t = (d_la - s).max(0.0);
            acc += g * t * t;
        }
        p * acc
    }
}
