//! Aggregates of many unrolls in the seed paper's Table 1 layout.

use serde::{Deserialize, Serialize};

use super::{CollisionCategory, Metrics, Validator};

/// Counts over a set of scenarios: how many have each failure, raw and after l5kit's
/// intervention processing.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub scenarios: usize,
    pub collision_front: usize,
    pub collision_rear: usize,
    pub collision_side: usize,
    /// Distance-to-reference failures (the paper's "off-road").
    pub off_road: usize,
    pub displacement: usize,
    pub aggressive_driving: usize,
    pub passive_ego: usize,
    pub aggressive_ego: usize,
    /// Scenarios with a collision the ego could have avoided (nuPlan's at-fault rule).
    pub at_fault: usize,
    /// At-fault collisions over all scenarios, one per track and scenario (nuPlan's
    /// `number_of_all_at_fault_collisions`, summed).
    pub at_fault_collisions: usize,
    /// Scenarios with a collision of each nuPlan category (a scenario may count in several).
    pub categories: CategoryCounts,
    /// The same five intervention validators, counting only each scenario's intervention.
    pub interventions: InterventionCounts,
    /// Total distance driven before the first intervention (m).
    pub driven_distance: f64,
}

/// One count per nuPlan collision category.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CategoryCounts {
    pub stopped_ego: usize,
    pub stopped_track: usize,
    pub active_front: usize,
    pub active_rear: usize,
    pub active_lateral: usize,
}

impl CategoryCounts {
    pub fn get(&self, c: CollisionCategory) -> usize {
        match c {
            CollisionCategory::StoppedEgo => self.stopped_ego,
            CollisionCategory::StoppedTrack => self.stopped_track,
            CollisionCategory::ActiveFront => self.active_front,
            CollisionCategory::ActiveRear => self.active_rear,
            CollisionCategory::ActiveLateral => self.active_lateral,
        }
    }

    pub fn get_mut(&mut self, c: CollisionCategory) -> &mut usize {
        match c {
            CollisionCategory::StoppedEgo => &mut self.stopped_ego,
            CollisionCategory::StoppedTrack => &mut self.stopped_track,
            CollisionCategory::ActiveFront => &mut self.active_front,
            CollisionCategory::ActiveRear => &mut self.active_rear,
            CollisionCategory::ActiveLateral => &mut self.active_lateral,
        }
    }

    /// One scenario's categories: 1 for each category some of its collisions fall in.
    pub fn of(m: &Metrics) -> CategoryCounts {
        let mut out = CategoryCounts::default();
        for c in CollisionCategory::ALL {
            *out.get_mut(c) = usize::from(m.has_category(c));
        }
        out
    }

    /// Adds another set of counts.
    pub fn add(&mut self, other: &CategoryCounts) {
        for c in CollisionCategory::ALL {
            *self.get_mut(c) += other.get(c);
        }
    }
}

/// Intervention-processed counts.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct InterventionCounts {
    pub collision_front: usize,
    pub collision_rear: usize,
    pub collision_side: usize,
    pub off_road: usize,
    pub displacement: usize,
}

impl Summary {
    /// Adds one scenario's metrics.
    pub fn add(&mut self, m: &Metrics) {
        self.scenarios += 1;
        let c = |v| usize::from(m.fails(v));
        self.collision_front += c(Validator::CollisionFront);
        self.collision_rear += c(Validator::CollisionRear);
        self.collision_side += c(Validator::CollisionSide);
        self.off_road += c(Validator::DistanceToReference);
        self.displacement += c(Validator::Displacement);
        self.passive_ego += c(Validator::PassiveEgo);
        self.aggressive_ego += c(Validator::AggressiveEgo);
        self.aggressive_driving += usize::from(m.aggressive_driving);
        self.at_fault += usize::from(m.at_fault());
        self.at_fault_collisions += m.at_fault_collisions();
        self.categories.add(&CategoryCounts::of(m));
        self.driven_distance += m.driven_distance_before_intervention;
        if let Some(f) = m.intervention {
            let i = &mut self.interventions;
            match f.validator {
                Validator::CollisionFront => i.collision_front += 1,
                Validator::CollisionRear => i.collision_rear += 1,
                Validator::CollisionSide => i.collision_side += 1,
                Validator::DistanceToReference => i.off_road += 1,
                Validator::Displacement => i.displacement += 1,
                Validator::PassiveEgo | Validator::AggressiveEgo => {}
            }
        }
    }

    /// The summary of a set of metrics.
    pub fn of<'a>(metrics: impl IntoIterator<Item = &'a Metrics>) -> Summary {
        let mut s = Summary::default();
        metrics.into_iter().for_each(|m| s.add(m));
        s
    }
}
