//! What a trained policy is: every hyper-parameter of a run ([`Config`]), the networks of
//! §4.1, their checkpoints and exported weights, and the plain-Rust kernels that run the
//! policy's mean, the implicit model and the learner's matrix products without libtorch's
//! per-call overhead, and the hand-off between the threads that split that work.

pub mod checkpoint;
pub mod config;
pub mod handoff;
pub mod implicit;
pub mod kernels;
pub mod networks;
pub mod policy_mean;
pub mod stop;
pub mod weights;

pub use config::{Algo, Config, UpdateThreads};
