//! Pedestrians: walking up and down the sidewalks (or standing), never on the carriageway.
//!
//! Sidewalk lines run 1 m outside the road edge and pedestrians keep 0.3-2.3 m further out, one
//! band per walking direction so that people walking towards each other do not pass through
//! each other. They turn round at the ends of their sidewalk. Nobody crosses the road: crossing
//! at crosswalks is not modelled.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::agents::Kind;
use super::layout::Sidewalk;
use crate::DT;
use crate::geometry::Vec2;
use crate::zarr::records::NUM_LABELS;

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Pedestrian {
    sidewalk: usize,
    /// Metres along the sidewalk.
    u: f64,
    /// +1 or -1 along the sidewalk direction.
    dir: f64,
    /// m/s; 0 for someone standing.
    pub speed: f64,
    /// Metres out from the sidewalk line.
    lateral: f64,
    /// Heading of a standing pedestrian.
    standing_yaw: f64,
    pub extent: [f64; 3],
    pub labels: [f32; NUM_LABELS],
}

impl Pedestrian {
    /// A pedestrian somewhere in `u_range` of `sidewalk`.
    pub fn draw(
        rng: &mut ChaCha8Rng,
        sidewalks: &[Sidewalk],
        sidewalk: usize,
        u_range: (f64, f64),
    ) -> Pedestrian {
        let len = sidewalks[sidewalk].len;
        let (lo, hi) = (u_range.0.clamp(0.0, len), u_range.1.clamp(0.0, len));
        let u = lo + (hi - lo) * rng.random::<f64>();
        let standing = rng.random::<f64>() < 0.25;
        let dir = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let speed = if standing {
            0.0
        } else {
            rng.random_range(0.9..1.6)
        };
        let lateral = if dir > 0.0 {
            rng.random_range(0.3..1.2)
        } else {
            rng.random_range(1.4..2.3)
        };
        let standing_yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let extent = Kind::Pedestrian.draw_extent(rng);
        let labels = Kind::Pedestrian.draw_labels(rng);
        Pedestrian {
            sidewalk,
            u,
            dir,
            speed,
            lateral,
            standing_yaw,
            extent,
            labels,
        }
    }

    pub fn step(&mut self, sidewalks: &[Sidewalk]) {
        let len = sidewalks[self.sidewalk].len;
        self.u += self.dir * self.speed * DT;
        if self.u > len {
            self.u = (2.0 * len - self.u).max(0.0);
            self.dir = -1.0;
        } else if self.u < 0.0 {
            self.u = (-self.u).min(len);
            self.dir = 1.0;
        }
    }

    /// Position and heading.
    pub fn pose(&self, sidewalks: &[Sidewalk]) -> (Vec2, f64) {
        let w = &sidewalks[self.sidewalk];
        let p = w.start + w.dir * self.u + w.normal * self.lateral;
        let yaw = if self.speed > 0.0 {
            let d = w.dir * self.dir;
            d.y.atan2(d.x)
        } else {
            self.standing_yaw
        };
        (p, yaw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn walkers_turn_round_at_the_ends_and_stay_beside_the_line() {
        let walks = [Sidewalk {
            start: Vec2::new(0.0, 5.0),
            dir: Vec2::new(1.0, 0.0),
            normal: Vec2::new(0.0, 1.0),
            len: 3.0,
        }];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut seen_moving = false;
        for _ in 0..20 {
            let mut p = Pedestrian::draw(&mut rng, &walks, 0, (0.0, 3.0));
            let (start, _) = p.pose(&walks);
            for _ in 0..200 {
                p.step(&walks);
                let (q, _) = p.pose(&walks);
                assert!((-1e-9..=3.0 + 1e-9).contains(&q.x), "{q:?}");
                assert!(q.y >= 5.3 - 1e-9 && q.y <= 7.3 + 1e-9);
                assert_eq!(q.y, start.y);
                seen_moving |= (q - start).norm() > 0.5;
            }
        }
        assert!(seen_moving);
    }
}
