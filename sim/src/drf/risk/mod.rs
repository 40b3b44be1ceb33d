//! Perceived risk (DRF.md section 2): the integral of the field over other vehicles' boxes,
//! weighted by their cost, by Gauss-Legendre quadrature on each box's own axes.
//!
//! The field's width (sigma ~ 0.4 m) is much smaller than a car, so rasters and midpoint grids
//! miss badly. Each box axis gets its own Gauss-Legendre order (2 to 6 points, then cells of 5)
//! from how many field widths the normalised offset n / sigma sweeps along it, so a car aligned
//! with the path typically gets 2 x 5 nodes and a crossing car more along its length; 4 points
//! along the path are used wherever a cut-off of the height (s = 0, or any d_la of the
//! look-ahead window) lies inside the box. Tests hold every case within 1 % of a fine
//! reference integral (the worst seen is 0.3 %).
//!
//! A node's weight times the lateral Gaussian does not depend on the speed, so the quadrature
//! can be kept as [`RiskSamples`] (arc length s, weight g) and the risk re-evaluated for any
//! look-ahead d_la and height p as `p * sum g (d_la - s)^2 over s <= d_la` (see
//! [`super::speed`] for the closed-form inverse).
//!
//! The module is split by what changes for what reason, so that tuning the accuracy of the
//! integral never touches the sums that the controllers and metrics read, and the reverse:
//! - `quadrature`: the Gauss-Legendre tables and the choice of order and cells per box axis
//!   (numbers fixed by the accuracy tests, edited only to trade nodes for accuracy);
//! - `nodes`: where a box's nodes lie on the field (culling, the seam split, the node loop),
//!   the one place that knows the field's geometry;
//! - `samples`: the nodes kept as (s, g) pairs and their risk for any look-ahead;
//! - this file: the risk sums themselves, [`box_risk`] and [`perceived_risk`].
//!
//! Moving code between these files changes no arithmetic: every node is visited in the same
//! order with the same operations, so results are bit-identical to the single-file version.

mod nodes;
mod quadrature;
mod samples;

use crate::geometry::{OrientedBox, Pose2};

use super::field::Field;
use super::params::FieldParams;

pub(crate) use nodes::BoxInField;
use nodes::for_each_node;
pub use quadrature::{CULL_SIGMAS, MAX_CELLS, SIGMAS_PER_CELL};
pub use samples::RiskSamples;

/// The risk a box adds for look-ahead `d_la`, height `p` and cost per square metre `cost`.
///
/// The nodes are those of [`RiskSamples::add_box`] for the window `[0, d_la]`, so samples
/// gathered from look-ahead 0 reproduce this value exactly for any `d_la` they serve.
pub fn box_risk(field: &Field, b: &OrientedBox, d_la: f64, p: f64, cost: f64) -> f64 {
    let mut acc = 0.0;
    for_each_node(field, b, 0.0, d_la, |s, g| {
        let t = d_la - s;
        acc += g * t * t;
    });
    p * cost * acc
}

/// The risk a vehicle at `pose` with `speed` and `steering` perceives from `others` (each a
/// vehicle footprint at the field's vehicle cost).
pub fn perceived_risk(
    pose: Pose2,
    speed: f64,
    steering: f64,
    others: impl IntoIterator<Item = OrientedBox>,
    params: &FieldParams,
) -> f64 {
    let field = Field::new(pose, steering, params);
    let d_la = params.d_la(speed);
    others
        .into_iter()
        .map(|b| box_risk(&field, &b, d_la, params.p, params.vehicle_cost))
        .sum()
}

#[cfg(test)]
mod tests;
