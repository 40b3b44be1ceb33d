//! What the synthetic agents are: classes, box sizes, IDM drivers and the detector's label
//! probabilities, all drawn from the scene's RNG.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::zarr::records::NUM_LABELS;

use super::idm::Idm;

/// The agent classes the generator produces, with their Lyft label indices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    Car,
    Van,
    Truck,
    Bus,
    Pedestrian,
}

impl Kind {
    pub fn label(&self) -> usize {
        match self {
            Kind::Car => 3,
            Kind::Van => 4,
            Kind::Bus => 6,
            Kind::Truck => 7,
            Kind::Pedestrian => 14,
        }
    }

    /// Labels a detector confuses this class with (they share the leftover probability).
    fn confusions(&self) -> &'static [usize] {
        match self {
            Kind::Car => &[4, 7, 9, 1],
            Kind::Van => &[3, 7, 9],
            Kind::Truck => &[6, 4, 9],
            Kind::Bus => &[7, 9, 4],
            Kind::Pedestrian => &[12, 10, 1],
        }
    }

    /// A vehicle class for a route: through routes see some trucks and buses.
    pub fn draw_vehicle(rng: &mut ChaCha8Rng, heavy_ok: bool) -> Kind {
        let u: f64 = rng.random();
        if heavy_ok {
            match u {
                u if u < 0.87 => Kind::Car,
                u if u < 0.91 => Kind::Van,
                u if u < 0.97 => Kind::Truck,
                _ => Kind::Bus,
            }
        } else if u < 0.95 {
            Kind::Car
        } else {
            Kind::Van
        }
    }

    /// (length, width, height) in metres. Turning routes only carry cars and vans, whose
    /// lengths stay within [`super::layout::TURN_MAX`].
    pub fn draw_extent(&self, rng: &mut ChaCha8Rng) -> [f64; 3] {
        match self {
            Kind::Car => [
                rng.random_range(4.15..4.85),
                rng.random_range(1.78..1.98),
                rng.random_range(1.45..1.75),
            ],
            Kind::Van => [
                rng.random_range(4.9..5.5),
                rng.random_range(1.95..2.05),
                rng.random_range(1.9..2.4),
            ],
            Kind::Truck => [
                rng.random_range(7.0..9.5),
                rng.random_range(2.35..2.55),
                rng.random_range(2.9..3.6),
            ],
            Kind::Bus => [
                rng.random_range(10.5..12.2),
                rng.random_range(2.5..2.6),
                rng.random_range(3.0..3.3),
            ],
            Kind::Pedestrian => [
                rng.random_range(0.5..0.75),
                rng.random_range(0.5..0.75),
                rng.random_range(1.55..1.9),
            ],
        }
    }

    /// A driver for this vehicle class around the scene's flow speed.
    pub fn draw_driver(&self, rng: &mut ChaCha8Rng, flow_speed: f64) -> Idm {
        let heavy = matches!(self, Kind::Truck | Kind::Bus);
        Idm {
            v0: flow_speed * rng.random_range(0.85..1.15) * if heavy { 0.9 } else { 1.0 },
            t_headway: if heavy {
                rng.random_range(1.5..2.0)
            } else {
                rng.random_range(1.1..1.7)
            },
            s0: if heavy {
                3.0
            } else {
                rng.random_range(2.0..2.8)
            },
            a_max: if heavy {
                rng.random_range(0.8..1.1)
            } else {
                rng.random_range(1.2..1.8)
            },
            b: if heavy { 1.8 } else { 2.0 },
        }
    }

    /// Detector label probabilities: the true class between 0.62 and 0.97, the rest spread over
    /// the classes it is confused with, so the argmax is always the true class, nothing is
    /// one-hot and the f32 values sum to 1 (to rounding).
    pub fn draw_labels(&self, rng: &mut ChaCha8Rng) -> [f32; NUM_LABELS] {
        let p_true: f64 = rng.random_range(0.62..0.97);
        let rest = 1.0 - p_true;
        let conf = self.confusions();
        let weights: Vec<f64> = conf.iter().map(|_| rng.random_range(0.05..1.0)).collect();
        let total: f64 = weights.iter().sum();
        let mut p = [0.0f32; NUM_LABELS];
        for (&label, w) in conf.iter().zip(&weights) {
            p[label] = (rest * w / total) as f32;
        }
        let others: f32 = p.iter().sum();
        p[self.label()] = 1.0 - others;
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn labels_are_a_distribution_with_the_true_argmax() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for kind in [
            Kind::Car,
            Kind::Van,
            Kind::Truck,
            Kind::Bus,
            Kind::Pedestrian,
        ] {
            for _ in 0..200 {
                let p = kind.draw_labels(&mut rng);
                let sum: f32 = p.iter().sum();
                assert!((sum - 1.0).abs() < 1e-5, "{sum}");
                let best = crate::scene::AgentClass::from_probabilities(&p);
                assert_eq!(best.label(), kind.label());
                assert!(p[kind.label()] < 1.0 && p[kind.label()] > 0.5);
                assert!(p.iter().all(|&x| (0.0..=1.0).contains(&x)));
            }
        }
    }
}
