//! The evaluator service: follows the published weights and answers gRPC queries with the
//! test policies — the model-free mean or sample, and decision-time tree planning (Q-backup,
//! π-Q-backup) — for single observations (`Act`), whole evaluations (`Evaluate`) and `Status`.

pub mod engine;
pub mod server;
pub mod service;

pub use server::{Args, serve, serve_on};
