//! DRF data augmentation (the seed paper's third contribution): critical traffic replayed with
//! a DRF-controlled ego that keeps its logged path and shows a chosen desired behaviour, so
//! that the unrolls become new expert demonstrations for retraining the IL policy.
//!
//! - [`behaviour`]: named desired behaviours ([`EgoBehaviour`]) and their TOML files;
//! - [`ego`]: [`DrfEgo`], the [`crate::rollout::EgoPolicy`] that drives along the logged path;
//! - [`pick`]: [`CriticalPick`], the scenario and combination a search picked;
//! - [`dagger`]: [`CriticalWindow`] and [`query_expert`], the DRF ego queried from the states
//!   a policy reaches in the critical traffic (fine-tuning in that traffic, DAgger-style);
//! - [`demo`]: replaying, checking and writing demonstrations as Lyft-format scenes with
//!   provenance.
//!
//! Like the rest of the DRF side this is deterministic f64 with no state outside the unroll,
//! so a demonstration is the same on any machine and in any batch.

pub mod behaviour;
pub mod dagger;
pub mod demo;
pub mod ego;
pub mod pick;

pub use behaviour::{
    BUILTIN_BEHAVIOURS, BehaviourError, BehaviourSet, EgoBehaviour, FollowedRule, NamedBehaviour,
};
pub use dagger::{CriticalWindow, DaggerError, ExpertQuery, first_collision_step, query_expert};
pub use demo::{
    AugmentConfig, AugmentError, AugmentSummary, DEMONSTRATION_HISTORY, Demonstration,
    PROVENANCE_KEY, Provenance, Rejection, SceneProvenance, demonstrate, demonstrate_all,
    demonstrate_all_with, demonstration_contents, representable_yaw, write_demonstrations,
    yaw_rotation,
};
pub use ego::{DrfEgo, EgoStep, is_followed};
pub use pick::{CriticalPick, PickError, ResolvedPick};

#[cfg(test)]
mod tests;
