//! The gRPC services: [`search::SearchApi`] for clients and [`work::WorkApi`] for workers.
//! Handlers only convert, call the store and map errors through [`crate::Error`].

pub mod lease;
pub mod rounds;
pub mod search;
pub mod views;
pub mod watch;
pub mod work;
