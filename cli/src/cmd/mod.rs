//! One module per subcommand.

pub mod augment;
pub mod backup;
pub mod bench_up;
pub mod chaos;
pub mod client;
pub mod coordinator;
pub mod critical;
pub mod cycle;
pub mod demo;
pub mod eval;
pub mod export;
pub mod health;
pub mod inspect;
pub mod policies;
pub mod policy;
pub mod render;
pub mod results;
pub mod rounds;
pub mod search;
pub mod simulate;
pub mod submit;
pub mod synth;
pub mod trainer;
pub mod up;
pub mod worker;
