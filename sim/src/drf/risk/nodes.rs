//! Where a box's quadrature nodes lie on a field: locating the box, culling it, splitting it
//! at the field's seam, and visiting each node as (arc length s, weight x lateral Gaussian).
//!
//! This is the only part of the risk integral that knows the field's geometry (arcs, the seam
//! where s jumps, the widths sigma(s)); the rule it applies on each axis comes from
//! [`super::quadrature`], and what is summed over the nodes is the caller's ([`super::box_risk`],
//! [`super::RiskSamples`]), so both sums see exactly the same nodes.

use std::f64::consts::PI;

use crate::drf::field::{Field, FieldPoint, Local};
use crate::geometry::OrientedBox;

use super::quadrature::{CULL_SIGMAS, axis_rule, rule};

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
