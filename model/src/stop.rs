//! A process-wide stop request (SIGTERM, Ctrl-C): training finishes the iteration it is in,
//! writes a checkpoint and returns, so a stopped service loses nothing it has learned.

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

/// Asks training to stop at the next iteration boundary. Async-signal-safe (one atomic store),
/// so a signal handler may call it.
pub fn request() {
    REQUESTED.store(true, Ordering::SeqCst);
}

pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

/// The error a segment source returns when it gave up waiting because a stop was requested;
/// the trainer treats it as the end of training, not as a failure.
#[derive(Debug)]
pub struct Stopped;

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("stopped on request")
    }
}

impl std::error::Error for Stopped {}
