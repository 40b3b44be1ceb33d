//! The Gauss-Legendre rules and how many points and cells each box axis gets.
//!
//! Kept apart from the node loop ([`super::nodes`]) because these are tuned constants, each
//! justified by the accuracy tests in `risk/tests.rs`: changing a span limit or the cell size
//! trades nodes (and so every controller's cost) against the 1 % bound, and nothing else.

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
pub(super) fn rule(n: usize) -> (&'static [f64], &'static [f64]) {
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
pub(super) fn axis_rule(span_sigmas: f64, s_span: f64, cut_inside: bool) -> (usize, usize) {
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
