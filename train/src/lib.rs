//! Training PTN and its baselines (Algorithm 2): PPN targets (GAE, returns, d-step
//! look-ahead masks), the PTN/PPN/PPO objectives with grounded clipping (§3.1, A.3), their
//! hand-written backward pass, Adam, the update step over a batch of segments, and the
//! one-process trainer with its run folder, checkpoints, plots and TensorBoard events.

pub mod adam;
pub mod backprop;
pub mod loss;
pub mod plot;
pub mod report;
pub mod run;
pub mod targets;
pub mod tensorboard;
pub mod thread_trial;
pub mod trainer;
pub mod update;

pub use report::{Evaluation, IterationReport};
pub use run::RunDir;
pub use trainer::Trainer;
