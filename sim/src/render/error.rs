//! Why a rendering failed: bad options, a rollout that does not fit its scenario, a panel of a
//! comparison that does not fit, or output.

use std::path::PathBuf;

/// A boxed encoder error (the PNG and GIF encoders have their own error types).
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Everything that can go wrong while rendering.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("render option `{field}`: {reason}")]
    BadOption { field: &'static str, reason: String },
    #[error("step {t} is beyond the rollout's last step {steps}")]
    StepOutOfRange { t: usize, steps: usize },
    #[error("rollout does not fit its scenario: `{field}` is {got}, expected {expected}")]
    Mismatch {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    /// One panel of a comparison is wrong; `source` says how (a [`RenderError::Mismatch`]
    /// names the field).
    #[error("comparison panel {index} (`{title}`): {cause}")]
    Panel {
        index: usize,
        title: String,
        cause: Box<RenderError>,
    },
    /// The bundled font did not load (a broken build, never bad input).
    #[error("the bundled font `{name}` does not parse: {reason}")]
    Font { name: &'static str, reason: String },
    #[error("encoding {format} failed: {cause}")]
    Encode {
        format: &'static str,
        cause: BoxError,
    },
    #[error("writing {}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
}
