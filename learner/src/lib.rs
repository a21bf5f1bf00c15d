//! The learner service: actors stream trajectory segments over gRPC; the trainer learns from
//! them (synchronously, the paper's algorithm, or with bounded staleness) and publishes each
//! new weights version to every actor and evaluator that watches.

pub mod registry;
pub mod server;
pub mod service;
pub mod source;

pub use server::{Bound, Options, Serving, train_distributed};
pub use source::Mode;
