//! One module per subcommand.

pub mod demo;
pub mod inspect;
pub mod policy;
pub mod render;
pub mod search;
pub mod simulate;
pub mod synth;
