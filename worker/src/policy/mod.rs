//! The imitation-learning ego policy (POLICY.md): vectorised features, the Urban Driver network
//! with a spline (seed paper) or waypoint (baseline) head, closed-loop training with offline
//! expert queries (on logged windows, and DAgger in critical traffic with the DRF ego as the
//! expert: [`dagger`]), checkpoints with verified manifests, and frozen batched inference behind
//! [`drfsearch_sim::rollout::EgoPolicy`]; also what a trainer process needs around them: the
//! training run's loop and checkpoint cadence ([`run`]) and checkpoint verification, version
//! naming and the publish client ([`publish`]).

pub mod error;
pub mod features;
pub mod folded;
mod fused;
pub mod kernels;
pub mod model;
pub mod ops;
#[cfg(feature = "clap")]
pub mod options;
pub mod spline;

pub use candle_core::Device;
pub use error::Error;
pub use features::{FeatureBatch, FeatureConfig, ModelInputs};
pub use folded::FoldedWeights;
pub use model::{HeadKind, Mode, ModelConfig, Preset, UrbanDriver};
pub mod bench;
pub mod checkpoint;
pub mod dagger;
pub mod eval;
pub mod params;
pub mod planner;
pub mod probe;
pub mod publish;
pub mod run;
pub mod table;
pub mod train;

pub use checkpoint::{AugmentationInfo, CriticalInfo, DatasetFingerprint, Manifest};
pub use dagger::{CriticalData, DaggerConfig};
pub use planner::{ConstantSpeed, IlPolicy, InferenceOptions, on_one_thread};
pub use table::{Table2, TableConfig, TableWindow, evaluate_windows, mcnemar_exact};
pub use train::{AugmentationMode, AugmentedData, Pick, TrainConfig, Trainer, TrainingData};
