//! One module per subcommand.

pub mod inspect;
pub mod render;
pub mod simulate;
pub mod synth;
