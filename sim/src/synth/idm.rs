//! The Intelligent Driver Model (Treiber, Hennecke & Helbing 2000) for longitudinal control.
//!
//! `a = a_max [1 - (v / v0)^4 - (s* / s)^2]` with the desired gap
//! `s* = s0 + max(0, v T + v dv / (2 sqrt(a_max b)))`, `s` the bumper-to-bumper gap to the
//! leader and `dv = v - v_leader`. Standard parameter ranges: `a_max` 1-2 m/s^2, `b` about
//! 2 m/s^2, `T` 1-2 s, `s0` about 2 m.

/// One driver's IDM parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Idm {
    /// Desired speed, m/s.
    pub v0: f64,
    /// Desired time headway, s.
    pub t_headway: f64,
    /// Minimum bumper-to-bumper gap at standstill, m.
    pub s0: f64,
    /// Maximum acceleration, m/s^2.
    pub a_max: f64,
    /// Comfortable deceleration, m/s^2.
    pub b: f64,
}

/// Physical braking limit applied to the IDM output (m/s^2); the position clamp of the
/// simulator, not this, is what rules out overlaps.
pub(crate) const MAX_BRAKE: f64 = 9.0;

impl Idm {
    /// Acceleration with an optional leader `(bumper gap, leader speed)`.
    pub fn accel(&self, v: f64, leader: Option<(f64, f64)>) -> f64 {
        let r = v / self.v0.max(0.1);
        let free = 1.0 - (r * r) * (r * r);
        let interaction = leader.map_or(0.0, |(gap, vl)| {
            let s_star = self.s0
                + (v * self.t_headway + v * (v - vl) / (2.0 * (self.a_max * self.b).sqrt()))
                    .max(0.0);
            let s = gap.max(0.05);
            (s_star / s) * (s_star / s)
        });
        (self.a_max * (free - interaction)).max(-MAX_BRAKE)
    }

    /// The equilibrium speed for a bumper gap (inverting `s* = s0 + v T` at `dv = 0`, capped at
    /// the desired speed): a safe initial speed behind a leader.
    pub fn equilibrium_speed(&self, gap: f64) -> f64 {
        ((gap - self.s0) / self.t_headway).clamp(0.0, self.v0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn car() -> Idm {
        Idm {
            v0: 12.0,
            t_headway: 1.5,
            s0: 2.0,
            a_max: 1.5,
            b: 2.0,
        }
    }

    #[test]
    fn free_road_accelerates_to_v0_and_no_further() {
        let m = car();
        assert!((m.accel(0.0, None) - 1.5).abs() < 1e-12);
        assert!(m.accel(12.0, None).abs() < 1e-12);
        assert!(m.accel(13.0, None) < 0.0);
    }

    #[test]
    fn following_brakes_harder_when_closer_and_faster() {
        let m = car();
        let far = m.accel(10.0, Some((40.0, 10.0)));
        let near = m.accel(10.0, Some((10.0, 10.0)));
        let closing = m.accel(10.0, Some((10.0, 5.0)));
        assert!(far > near && near > closing, "{far} {near} {closing}");
        // At the equilibrium gap s0 + vT of a same-speed leader the acceleration is that of
        // the free term minus one a_max.
        let v = 8.0;
        let eq = m.accel(v, Some((m.s0 + v * m.t_headway, v)));
        let r: f64 = v / 12.0;
        assert!((eq - 1.5 * (1.0 - r.powi(4) - 1.0)).abs() < 1e-12);
        assert!((m.equilibrium_speed(2.0 + 1.5 * 6.0) - 6.0).abs() < 1e-12);
    }
}
