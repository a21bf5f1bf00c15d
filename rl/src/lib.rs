//! Learning for PTN and its baselines: the networks (§4.1), PPN targets (GAE, returns, d-step
//! look-ahead masks), the PTN/PPN/PPO objectives with grounded clipping (§3.1, A.3), Adam,
//! PPO2-style normalisers, and the single-process trainer (Algorithm 2) with checkpoints.

pub mod adam;
pub mod backprop;
pub mod config;
pub mod loss;
pub mod model;
pub mod normalize;
pub mod targets;

pub use config::{Algo, Config};
pub mod checkpoint;
pub mod collector;
pub mod learner;
pub mod plot;
pub mod policy_mean;
pub mod run;
pub mod segment;
pub mod stop;
pub mod trainer;

pub use run::RunDir;
pub use trainer::{IterationReport, Trainer};
pub mod agent;
pub mod experiments;
pub mod planner;
pub mod weights;
