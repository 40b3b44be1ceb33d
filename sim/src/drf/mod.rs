//! The Driver's Risk Field (DRF.md): the field of one vehicle, the risk it perceives from other
//! vehicles, the closed-form speed for a target risk, DRF-controlled traffic agents and the
//! ego's perceived risk for the aggressive-driving metric.
//!
//! - [`params`]: [`DrfParams`], [`FieldParams`] and the named presets;
//! - [`palette`]: user-extensible named behaviours (TOML / JSON) and the binary search palette;
//! - [`field`]: the field's geometry (arc or straight) and value;
//! - [`risk`]: Gauss-Legendre risk integrals over oriented boxes, with culling;
//! - [`speed`]: the exact speed whose risk equals a target;
//! - [`controller`]: the velocity-only risk-threshold controller;
//! - [`path`]: logged paths by arc length, with extrapolation;
//! - [`agent`]: [`DrfTraffic`], the [`crate::rollout::TrafficModel`] of DRF agents;
//! - [`ego`]: the ego's perceived risk and the aggressive-driving flag.

pub mod agent;
pub mod controller;
pub mod ego;
pub mod field;
pub mod palette;
pub mod params;
pub mod path;
pub mod risk;
pub mod speed;

#[cfg(test)]
mod behaviour_tests;

pub use agent::{DrfTraffic, DrfTrafficError, SharedDecisions};
pub use controller::{ControlCase, Decision, next_speed, sample_window};
pub use ego::{AggressiveDrivingConfig, ego_risk, steering_between};
pub use field::{Field, FieldPoint};
pub use palette::{BehaviourPalette, BinaryNames, BinaryPalette, PaletteError};
pub use params::{DesiredSpeed, DrfParams, FieldParams, ParamsError};
pub use path::{LoggedPath, PathCursor};
pub use risk::{RiskSamples, box_risk, perceived_risk};
pub use speed::speed_for_risk;
