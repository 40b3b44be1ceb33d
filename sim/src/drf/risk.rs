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

use std::f64::consts::PI;

use crate::geometry::{OrientedBox, Pose2};

use super::field::{Field, FieldPoint, Local};
use super::params::FieldParams;

/// Gauss-Legendre rules on [-1, 1]: (abscissae, weights) for 2, 3, 4, 5 and 6 points.
const GL2: ([f64; 2], [f64; 2]) = (
    [-0.577_350_269_189_625_8, 0.577_350_269_189_625_8],
    [1.0, 1.0],
);
const GL3: ([f64; 3], [f64; 3]) = (
    [-0.774_596_669_241_483_4, 0.0, 0.774_596_669_241_483_4],
    [
        0.555_555_555_555_555_6,
        0.888_888_888_888_889,
        0.555_555_555_555_555_6,
    ],
);
const GL4: ([f64; 4], [f64; 4]) = (
    [
        -0.861_136_311_594_052_6,
        -0.339_981_043_584_856_3,
        0.339_981_043_584_856_3,
        0.861_136_311_594_052_6,
    ],
    [
        0.347_854_845_137_453_9,
        0.652_145_154_862_546_1,
        0.652_145_154_862_546_1,
        0.347_854_845_137_453_9,
    ],
);
const GL5: ([f64; 5], [f64; 5]) = (
    [
        -0.906_179_845_938_664,
        -0.538_469_310_105_683_1,
        0.0,
        0.538_469_310_105_683_1,
        0.906_179_845_938_664,
    ],
    [
        0.236_926_885_056_189_1,
        0.478_628_670_499_366_5,
        0.568_888_888_888_888_9,
        0.478_628_670_499_366_5,
        0.236_926_885_056_189_1,
    ],
);
const GL6: ([f64; 6], [f64; 6]) = (
    [
        -0.932_469_514_203_152,
        -0.661_209_386_466_264_5,
        -0.238_619_186_083_196_9,
        0.238_619_186_083_196_9,
        0.661_209_386_466_264_5,
        0.932_469_514_203_152,
    ],
    [
        0.171_324_492_379_170_4,
        0.360_761_573_048_138_6,
        0.467_913_934_572_691,
        0.467_913_934_572_691,
        0.360_761_573_048_138_6,
        0.171_324_492_379_170_4,
    ],
);

/// The rule with `n` points (2..=6).
fn rule(n: usize) -> (&'static [f64], &'static [f64]) {
    match n {
        0..=2 => (&GL2.0, &GL2.1),
        3 => (&GL3.0, &GL3.1),
        4 => (&GL4.0, &GL4.1),
        5 => (&GL5.0, &GL5.1),
        _ => (&GL6.0, &GL6.1),
    }
}

/// Widest span of the field's Gaussian, in widths sigma, that a rule of 2, 3, 4, 5 and 6
/// points integrates to within 0.5 % for any offset (worst case over offsets, among integrals
/// above 1e-3 of the full Gaussian).
const SPAN_LIMITS: [f64; 5] = [0.8, 1.8, 3.4, 5.4, 6.8];
/// Beyond the 6-point limit an axis is split into cells of 5 points, each spanning at most this
/// many widths.
pub const SIGMAS_PER_CELL: f64 = 5.4;
/// Most cells along one box axis (a 12 m bus across a narrow field needs about 6).
pub const MAX_CELLS: usize = 16;
/// Boxes farther aside than this many field widths are culled (exp(-32) ~ 1e-14).
pub const CULL_SIGMAS: f64 = 8.0;

/// Points and cells of the rule for one box axis: the Gaussian across the field needs more
/// points the more field widths the axis spans; the height along the path is quadratic in s
/// (exact with 2 points) except where a cut-off (s = 0, or d_la anywhere in the look-ahead
/// window) lies inside the box, which takes 4.
fn axis_rule(span_sigmas: f64, s_span: f64, cut_inside: bool) -> (usize, usize) {
    let gauss = SPAN_LIMITS
        .iter()
        .position(|&lim| span_sigmas <= lim)
        .map(|k| (k + 2, 1));
    let (n, cells) = gauss.unwrap_or_else(|| {
        let c = (span_sigmas / SIGMAS_PER_CELL).ceil();
        (
            5,
            if c.is_finite() {
                (c as usize).clamp(1, MAX_CELLS)
            } else {
                MAX_CELLS
            },
        )
    });
    let n = if cut_inside && s_span > 0.2 {
        n.max(4)
    } else {
        n
    };
    (n, cells)
}

/// Visits the quadrature nodes of box `b` that lie on the field with `0 <= s <= d_max`, as
/// `(s, weight * exp(-n^2 / (2 sigma^2)))`, the weight including the area element. The rule is
/// chosen for look-aheads in `[d_min, d_max]`. Boxes that cannot reach that part of the field
/// are skipped without visiting anything.
#[inline]
pub(crate) fn for_each_node(
    field: &Field,
    b: &OrientedBox,
    d_min: f64,
    d_max: f64,
    visit: impl FnMut(f64, f64),
) {
    if let Some(at) = BoxInField::locate(field, b, d_max) {
        for_each_node_at(field, b, &at, d_min, d_max, visit)
    }
}

/// A box's centre in a field's coordinates, computed once per box and field.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BoxInField {
    pub centre: Local,
    pub point: FieldPoint,
}

impl BoxInField {
    /// Locates box `b` in `field`, or returns `None`, before the costly arc coordinates, when
    /// no point of the box can matter within arc length `reach` of the car:
    /// - the box lies farther than `reach` in a straight line (a point at arc length `s <=
    ///   reach` is within `s` of the car along the chord, so such a box meets the field only
    ///   far aside of its path, or where its height has fallen to nothing);
    /// - the box lies wholly behind the car (local x < 0), where a straight path has no field
    ///   and an arc has only arc lengths above pi R.
    ///
    /// Most of a street's vehicles are rejected by these two tests, which cost a few
    /// multiplications against an `atan2` and a full quadrature setup.
    #[inline]
    pub fn locate(field: &Field, b: &OrientedBox, reach: f64) -> Option<Self> {
        let centre = field.local(b.center);
        // Half the diagonal (sqrt rather than the slower, overflow-safe hypot).
        let h = 0.5 * (b.length * b.length + b.width * b.width).sqrt();
        let r = reach + h;
        if centre.x * centre.x + centre.y * centre.y > r * r {
            return None;
        }
        if centre.x < -h && field.radius().is_none_or(|radius| PI * radius > reach) {
            return None;
        }
        Some(BoxInField {
            centre,
            point: field.point_local(centre),
        })
    }
}

/// [`for_each_node`] with the box's centre already located.
#[inline]
pub(crate) fn for_each_node_at(
    field: &Field,
    b: &OrientedBox,
    at: &BoxInField,
    d_min: f64,
    s_max: f64,
    mut visit: impl FnMut(f64, f64),
) {
    if s_max.is_nan() || s_max < 0.0 {
        return;
    }
    let (centre, fc) = (at.centre, at.point);
    // The box's half-extents across the path (along the direction in which the lateral offset
    // grows at its centre) and along it.
    let (uf, ul) = b.axes();
    let (uf, ul) = (field.local_dir(uf), field.local_dir(ul));
    let lat = field.lateral_dir_local(centre);
    let (hl, hw) = (0.5 * b.length, 0.5 * b.width);
    let (f_lat, l_lat) = (
        (uf.x * lat.x + uf.y * lat.y).abs(),
        (ul.x * lat.x + ul.y * lat.y).abs(),
    );
    let (f_tan, l_tan) = (
        (uf.x * lat.y - uf.y * lat.x).abs(),
        (ul.x * lat.y - ul.y * lat.x).abs(),
    );
    let across = hl * f_lat + hw * l_lat;
    let along = hl * f_tan + hw * l_tan;
    // Half the diagonal (sqrt rather than the slower, overflow-safe hypot).
    let h = 0.5 * (b.length * b.length + b.width * b.width).sqrt();
    // Ranges over the box of the lateral offset n = r - R and of s about the centre's: in the
    // frame of the centre's radius vector (length rc), a box point is (rc + a, t) with
    // |a| <= across and |t| <= along, so r lies in [rc - across, hypot(rc + across, along)]
    // and its angle from the centre's is at most atan(along / (rc - across)) (and at most
    // asin(h / rc)). On a straight path both are exact projections.
    let (n_lo, n_hi, ds, r_min) = match field.radius() {
        None => (
            fc.lateral - across,
            fc.lateral + across,
            along,
            f64::INFINITY,
        ),
        Some(radius) => {
            let rc = radius + fc.lateral;
            let r_min = rc - across;
            let r_far = rc + across;
            let n_hi = (r_far * r_far + along * along).sqrt() - radius;
            let mut angle = f64::INFINITY;
            if rc > h {
                angle = (h / rc).asin();
            }
            if r_min > 0.0 {
                angle = angle.min((along / r_min).atan());
            }
            (r_min.max(0.0) - radius, n_hi, radius * angle, r_min)
        }
    };
    let circ = field.circumference();
    let (lo, hi) = (fc.s - ds, fc.s + ds);
    let wraps = hi >= circ || lo < 0.0;
    let reaches = (lo <= s_max && hi >= 0.0) || hi >= circ || (lo < 0.0 && lo + circ <= s_max);
    if !reaches {
        return;
    }
    // Lateral culling with the widest sigma the box can meet, using only the outer or the
    // inner slope when the box lies on one side of the turn circle.
    let (slope_lo, slope_hi) = field.slopes_between(n_lo, n_hi);
    let n_near = if n_lo > 0.0 {
        n_lo
    } else if n_hi < 0.0 {
        -n_hi
    } else {
        0.0
    };
    // The part of the path the box's nodes can count on: s in [s_a, s_b].
    let (s_a, s_b) = match field.radius() {
        None => (lo.max(0.0), s_max.min(hi)),
        Some(_) if wraps => (0.0, s_max.min(circ)),
        Some(_) => (lo, s_max.min(hi)),
    };
    let sigma_max = slope_hi * s_b + field.c();
    if n_near > CULL_SIGMAS * sigma_max {
        return;
    }
    // The narrowest width on the box: at its nearest s (or at the car if it may wrap round).
    let sigma_min = slope_lo * s_a + field.c();
    // Cut-offs of the height inside the box: the car (s = 0) or any d_la of the window.
    let cut_inside = wraps || (lo <= s_max && hi >= d_min);
    // How far the normalised offset x = n / sigma moves along each box axis, in widths: the
    // change of n (its extent across the path plus the arc's bend, at most the box's whole
    // range of n) and the change of sigma with s felt at the largest offset, |dx| <= dn /
    // sigma + x d(sigma) / sigma. Arc length along an axis grows by R / r per metre along the
    // path, at most the box's usable range of s.
    let n_range = n_hi - n_lo;
    let bend = match field.radius() {
        Some(_) if r_min > h => (h * h / r_min).min(n_range),
        Some(_) => n_range,
        None => 0.0,
    };
    let stretch = match field.radius() {
        Some(radius) if r_min > 0.0 => radius / r_min,
        Some(_) => f64::INFINITY,
        None => 1.0,
    };
    // A box that wraps round is split at the seam (below), so the range of s within one piece
    // is at most the box's own.
    let s_range = (s_b - s_a).min(hi - lo).max(0.0);
    let x_far = (n_lo.abs().max(n_hi.abs()) / sigma_min).min(CULL_SIGMAS + 4.0);
    let slope = slope_hi;
    let span = |dn: f64, dt: f64| {
        let dn = (dn + bend).min(n_range);
        let ds = (dt * stretch).min(s_range);
        ((dn + x_far * slope * ds) / sigma_min, ds)
    };
    let (span_f, s_span_f) = span(2.0 * hl * f_lat, 2.0 * hl * f_tan);
    let (span_l, s_span_l) = span(2.0 * hw * l_lat, 2.0 * hw * l_tan);
    let (nf, cf_count) = axis_rule(span_f, s_span_f, cut_inside);
    let (nl, cl_count) = axis_rule(span_l, s_span_l, cut_inside);
    let near = field.near(centre, &fc, h);
    // A box that may wrap round meets the seam of the field, the half-line x = 0 of the local
    // frame on the car's side of the turn centre (the whole line on a straight path): s jumps
    // there from ~0 to ~2 pi R (or below 0), and the height and width with it. No smooth rule
    // integrates a jump well, so each inner row is split where it crosses the seam (the part
    // behind a straight-path car is dropped); the inner axis is then the one that crosses it
    // more steeply.
    let split = wraps;
    let f_axis = (uf, hl, nf, cf_count);
    let l_axis = (ul, hw, nl, cl_count);
    let ((uo, ho, no, co_count), (ui, hi_, ni, ci_count)) = if split && ul.x.abs() < uf.x.abs() {
        (l_axis, f_axis)
    } else {
        (f_axis, l_axis)
    };
    let (xo, wo) = rule(no);
    let (xi, wi) = rule(ni);
    let radius = field.radius();
    let mut visit_piece = |row: Local, wa: f64, t0: f64, t1: f64| {
        // A piece of the row gets its share of the row's cells.
        let cells = if t1 - t0 < 2.0 * hi_ {
            ((ci_count as f64 * (t1 - t0) / (2.0 * hi_)).ceil() as usize).clamp(1, ci_count)
        } else {
            ci_count
        };
        let ci = 0.5 * (t1 - t0) / cells as f64;
        let wa = wa * ci;
        for j in 0..cells {
            let mid = t0 + ci * (2 * j + 1) as f64;
            for (&xb, &wb) in xi.iter().zip(wi) {
                let bb = mid + ci * xb;
                let q = Local {
                    x: row.x + ui.x * bb,
                    y: row.y + ui.y * bb,
                };
                let p = field.point_near(q, &near);
                // A node farther aside than CULL_SIGMAS widths weighs below exp(-32): it is
                // skipped, as whole boxes are, and its exp with it.
                let (n2, sigma2) = (p.lateral * p.lateral, p.sigma * p.sigma);
                if p.s >= 0.0 && p.s <= s_max && n2 <= CULL_SIGMAS * CULL_SIGMAS * sigma2 {
                    visit(p.s, wa * wb * (-n2 / (2.0 * sigma2)).exp());
                }
            }
        }
    };
    // The inner integral, as a function of the outer coordinate u, has kinks where the seam
    // meets the ends of the rows (rows start or stop crossing it there): split the outer
    // interval at those u, each segment with its share of the cells.
    let mut breaks = [-ho, ho, ho, ho];
    let mut n_breaks = 1;
    if split && uo.x != 0.0 {
        for t in [-hi_, hi_] {
            let u = -(centre.x + ui.x * t) / uo.x;
            if u > -ho && u < ho {
                breaks[n_breaks] = u;
                n_breaks += 1;
            }
        }
    }
    breaks[n_breaks] = ho;
    breaks[1..n_breaks].sort_unstable_by(f64::total_cmp);
    for seg in breaks[..=n_breaks].windows(2) {
        let (u0, u1) = (seg[0], seg[1]);
        let cells = if u1 - u0 < 2.0 * ho {
            ((co_count as f64 * (u1 - u0) / (2.0 * ho)).ceil() as usize).clamp(1, co_count)
        } else {
            co_count
        };
        let co = 0.5 * (u1 - u0) / cells as f64;
        for i in 0..cells {
            let mid = u0 + co * (2 * i + 1) as f64;
            for (&xa, &wa) in xo.iter().zip(wo) {
                let a = mid + co * xa;
                let row = Local {
                    x: centre.x + uo.x * a,
                    y: centre.y + uo.y * a,
                };
                let wa = co * wa;
                let cut = if split && ui.x != 0.0 {
                    let t = -row.x / ui.x;
                    let on_seam =
                        t > -hi_ && t < hi_ && radius.is_none_or(|r| row.y + ui.y * t < r);
                    on_seam.then_some(t)
                } else {
                    None
                };
                match cut {
                    None => visit_piece(row, wa, -hi_, hi_),
                    Some(t) => {
                        // On a straight path only the part ahead of the car (x >= 0) counts.
                        let behind_first = ui.x > 0.0;
                        if radius.is_some() || !behind_first {
                            visit_piece(row, wa, -hi_, t);
                        }
                        if radius.is_some() || behind_first {
                            visit_piece(row, wa, t, hi_);
                        }
                    }
                }
            }
        }
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Vec2;
    use std::f64::consts::FRAC_PI_2;

    fn params() -> FieldParams {
        FieldParams::ego_default()
    }

    /// Risk of a 4.5 x 1.6 car centred at (d, shift) with yaw `yaw` for the DRF.md setting.
    fn risk_at(v: f64, d: f64, shift: f64, yaw: f64) -> f64 {
        let b = OrientedBox::new(Vec2::new(d, shift), yaw, 4.5, 1.6);
        perceived_risk(Pose2::default(), v, 0.0, [b], &params())
    }

    /// The exact integral by brute force: a fine grid of 2-point Gauss cells (n x n) over the
    /// box, which resolves the field's width and its cut-offs to far below 0.1 %.
    fn reference(field: &Field, b: &OrientedBox, d_la: f64, p: f64, cost: f64, n: usize) -> f64 {
        let (uf, ul) = b.axes();
        let g2 = 1.0 / 3f64.sqrt();
        let (cf, cl) = (0.5 * b.length / n as f64, 0.5 * b.width / n as f64);
        let mut acc = 0.0;
        for i in 0..n {
            for j in 0..n {
                let (mf, ml) = (
                    -0.5 * b.length + cf * (2 * i + 1) as f64,
                    -0.5 * b.width + cl * (2 * j + 1) as f64,
                );
                for a in [-g2, g2] {
                    for bb in [-g2, g2] {
                        let q = b.center + uf * (mf + cf * a) + ul * (ml + cl * bb);
                        acc += field.z(q, d_la, p);
                    }
                }
            }
        }
        acc * cf * cl * cost
    }

    #[test]
    fn reproduces_the_documented_magnitudes() {
        let cases = [
            (5.0, 6.0, 0.0, 2.08e4),
            (5.0, 10.0, 0.0, 1.58e4),
            (5.0, 20.0, 0.0, 6.3e3),
            (10.0, 10.0, 0.0, 5.84e4),
            (13.5, 10.0, 0.0, 1.04e5),
            (10.0, 10.0, 0.8, 3.06e4),
            (10.0, 10.0, 1.5, 2.47e3),
            (10.0, 10.0, 2.0, 84.0),
        ];
        for (v, d, shift, want) in cases {
            let got = risk_at(v, d, shift, 0.0);
            assert!(
                (got / want - 1.0).abs() < 0.02,
                "v {v} d {d} shift {shift}: {got} vs {want}"
            );
        }
        assert!(risk_at(10.0, 10.0, 3.5, 0.0) < 1.0);
    }

    #[test]
    fn quadrature_is_within_one_percent_of_the_exact_integral() {
        let pr = params();
        let cost = pr.vehicle_cost;
        // (steering, speed, box centre, yaw, length, width)
        let cases = [
            (0.0, 10.0, (10.0, 0.0), 0.0, 4.5, 1.6),
            (0.0, 10.0, (10.0, 0.8), 0.0, 4.5, 1.6),
            (0.0, 10.0, (10.0, 1.5), 0.0, 4.5, 1.6),
            (0.0, 10.0, (10.0, 2.0), 0.0, 4.5, 1.6),
            (0.0, 10.0, (10.0, -1.2), 0.0, 4.87, 1.85),
            (0.0, 5.0, (15.0, 0.3), 0.5, 4.5, 1.6),
            (0.0, 5.0, (15.0, 0.0), FRAC_PI_2, 4.5, 1.6),
            (0.0, 5.0, (15.0, 1.0), 1.0, 4.5, 1.6),
            (0.0, 8.0, (20.0, 0.0), 0.3, 12.0, 2.5),
            (0.0, 8.0, (25.0, 0.5), FRAC_PI_2, 12.0, 2.5),
            // Straddling the end of the field (d_la = 37).
            (0.0, 5.0, (36.0, 0.0), 0.0, 4.5, 1.6),
            (0.0, 5.0, (34.0, 0.2), 0.2, 4.5, 1.6),
            // Curved fields, left and right, on and off the arc.
            (0.1, 10.0, (12.0, 0.9), 0.1, 4.5, 1.6),
            (0.1, 10.0, (12.0, 1.7), 0.1, 4.5, 1.6),
            (-0.2, 8.0, (10.0, -3.0), -0.6, 4.5, 1.6),
            (0.4, 8.0, (2.0, 6.0), 2.0, 4.5, 1.8),
            (0.4, 8.0, (0.5, 7.5), 2.5, 4.5, 1.8),
            (-0.01, 13.5, (30.0, -2.3), -0.19, 4.5, 1.6),
        ];
        for (k, &(delta, v, (x, y), yaw, l, w)) in cases.iter().enumerate() {
            let field = Field::new(Pose2::new(0.0, 0.0, 0.0), delta, &pr);
            let b = OrientedBox::new(Vec2::new(x, y), yaw, l, w);
            let d_la = pr.d_la(v);
            let got = box_risk(&field, &b, d_la, pr.p, cost);
            let want = reference(&field, &b, d_la, pr.p, cost, 300);
            assert!(want > 1.0, "case {k}: reference {want} too small to test");
            assert!(
                (got / want - 1.0).abs() < 0.01,
                "case {k}: quadrature {got} vs reference {want}"
            );
            // Samples chosen for a window of look-aheads around or below d_la are as accurate
            // at d_la.
            for (d_min, d_max) in [(d_la - 8.0, d_la + 8.0), ((d_la - 20.0).max(0.0), d_la)] {
                let mut samples = RiskSamples::new();
                samples.add_box(&field, &b, d_min, d_max, cost);
                let got = samples.risk(d_la, pr.p);
                assert!(
                    (got / want - 1.0).abs() < 0.01,
                    "case {k}, window [{d_min}, {d_max}]: {got} vs reference {want}"
                );
            }
        }
    }

    /// Random boxes around fields from straight to very sharp turns (R down to 2 m, as a
    /// slow agent's pure-pursuit steering gives on a kinked logged path), cars to buses, many
    /// straddling the car or the arc's seam: the adaptive rule stays within 1 % of the fine
    /// reference wherever the box's risk is not negligible (above 1e-4 of the risk of the same
    /// box centred on the path at the car). (Before the seam split and the tighter bounds, 4 %
    /// of such boxes missed by 1-100 %.)
    #[test]
    fn random_boxes_match_the_reference_on_sharp_and_gentle_turns() {
        use rand::{Rng, SeedableRng};
        let pr = params();
        let cost = pr.vehicle_cost;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut tested, mut draws) = (0, 0);
        while tested < 40 {
            draws += 1;
            assert!(
                draws < 1000,
                "only {tested} boxes with a non-negligible risk"
            );
            let delta: f64 = match draws % 4 {
                0 => 0.0,
                1 => rng.random_range(-0.05..0.05),
                2 => rng.random_range(-0.3..0.3),
                _ => rng.random_range(0.5..0.7) * if rng.random_bool(0.5) { 1.0 } else { -1.0 },
            };
            let v = rng.random_range(0.0..15.0);
            let d_la = pr.d_la(v);
            let field = Field::new(Pose2::default(), delta, &pr);
            let (l, w) = if rng.random_bool(0.2) {
                (rng.random_range(8.0..12.0), rng.random_range(2.4..2.8))
            } else {
                (rng.random_range(3.5..5.0), rng.random_range(1.6..2.0))
            };
            let centre = Vec2::new(rng.random_range(-5.0..d_la), rng.random_range(-8.0..8.0));
            let b = OrientedBox::new(centre, rng.random_range(-3.2..3.2), l, w);
            let scale = pr.p * cost * d_la * d_la * l * w;
            if reference(&field, &b, d_la, pr.p, cost, 40) < 0.5e-4 * scale {
                continue;
            }
            let want = reference(&field, &b, d_la, pr.p, cost, 240);
            if want < 1e-4 * scale {
                continue;
            }
            tested += 1;
            let got = box_risk(&field, &b, d_la, pr.p, cost);
            assert!(
                (got / want - 1.0).abs() < 0.01,
                "draw {draws}: delta {delta} v {v} box {b:?}: {got} vs reference {want}"
            );
        }
    }

    #[test]
    fn zero_behind_and_far_aside() {
        assert_eq!(risk_at(10.0, -6.0, 0.0, 0.0), 0.0);
        assert_eq!(risk_at(10.0, 10.0, 10.0, 0.0), 0.0);
        assert_eq!(risk_at(10.0, 80.0, 0.0, 0.0), 0.0);
        // Behind a turning car too (its s wraps to almost a full circle, beyond d_la).
        let pr = params();
        let b = OrientedBox::new(Vec2::new(-6.0, 0.0), 0.0, 4.5, 1.6);
        assert_eq!(perceived_risk(Pose2::default(), 10.0, 0.05, [b], &pr), 0.0);
        assert_eq!(perceived_risk(Pose2::default(), 10.0, -0.05, [b], &pr), 0.0);
    }

    #[test]
    fn monotone_in_speed_and_symmetric() {
        for (d, shift, yaw) in [(10.0, 0.0, 0.0), (8.0, 1.1, 0.4), (25.0, -0.5, 1.2)] {
            let mut last = 0.0;
            for k in 0..60 {
                let v = 0.25 * k as f64;
                let r = risk_at(v, d, shift, yaw);
                assert!(r >= last, "d {d} v {v}: {r} < {last}");
                last = r;
                // Mirror image (y -> -y, yaw -> -yaw) on a straight path: same risk.
                let m = risk_at(v, d, -shift, -yaw);
                assert!((r - m).abs() <= 1e-9 * r.max(1.0), "{r} vs {m}");
            }
            assert!(last > 0.0);
        }
        // A left turn and the mirrored right turn see mirrored worlds identically.
        let pr = params();
        let b = OrientedBox::new(Vec2::new(12.0, 2.0), 0.3, 4.5, 1.6);
        let bm = OrientedBox::new(Vec2::new(12.0, -2.0), -0.3, 4.5, 1.6);
        let l = perceived_risk(Pose2::default(), 9.0, 0.15, [b], &pr);
        let r = perceived_risk(Pose2::default(), 9.0, -0.15, [bm], &pr);
        assert!(l > 100.0 && (l - r).abs() <= 1e-9 * l, "{l} vs {r}");
    }

    #[test]
    fn samples_reproduce_the_direct_risk() {
        let pr = params();
        let field = Field::new(Pose2::new(1.0, -2.0, 0.4), 0.07, &pr);
        let boxes = [
            OrientedBox::new(Vec2::new(12.0, 3.5), 0.5, 4.5, 1.8),
            OrientedBox::new(Vec2::new(20.0, 8.0), 0.45, 4.8, 2.0),
            OrientedBox::new(Vec2::new(-5.0, -4.0), 0.4, 4.5, 1.8),
        ];
        let mut samples = RiskSamples::new();
        let d_max = pr.d_la(15.0);
        for b in &boxes {
            samples.add_box(&field, b, 0.0, d_max, pr.vehicle_cost);
        }
        assert!(!samples.is_empty());
        for v in [0.0, 3.0, 7.5, 15.0] {
            let d = pr.d_la(v);
            let direct: f64 = boxes
                .iter()
                .map(|b| box_risk(&field, b, d, pr.p, pr.vehicle_cost))
                .sum();
            let s = samples.risk(d, pr.p);
            assert!(
                (direct - s).abs() <= 1e-9 * direct.max(1.0),
                "{direct} vs {s}"
            );
        }
    }
}
