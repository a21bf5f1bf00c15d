//! The evaluator service: follows the published weights and answers gRPC queries with the
//! test policies — the model-free mean or sample, and decision-time tree planning (Q-backup,
//! π-Q-backup) — for single observations (`Act`), whole evaluations (`Evaluate`) and `Status`.

pub mod core;
pub mod server;
pub mod service;

pub use server::{Args, serve, serve_on, shutdown_signal};

/// Logs to stderr through `tracing`: readable lines by default (`RUST_LOG` filters),
/// one JSON object per line with `PTN_LOG_FORMAT=json`.
pub fn init_logging() {
    use std::io::IsTerminal;
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if std::env::var("PTN_LOG_FORMAT").is_ok_and(|f| f == "json") {
        builder.json().init();
    } else {
        builder.with_ansi(std::io::stderr().is_terminal()).init();
    }
}
