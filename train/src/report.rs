//! What training reports as it goes, for logs, progress lines and the learner's status: a
//! leaf module, so that everything that logs a report can name it without the code that
//! makes it.

use ptn_tasks::Episode;

use crate::thread_trial::ThreadChoice;

/// Scalars logged per gradient step; per-depth lists hold one entry per depth.
#[derive(Clone, Debug, Default)]
pub struct LossStats {
    pub total: f64,
    pub policy: Vec<f64>,
    pub value: Vec<f64>,
    pub reward: Vec<f64>,
    pub entropy: f64,
    /// At depth 0: approximate KL(θ'‖θ) and the fraction of clipped ratios.
    pub approx_kl: f64,
    pub clip_fraction: f64,
}

impl LossStats {
    /// Adds `other` field by field (per-depth lists entry by entry, the longer list's length).
    pub fn add(&mut self, other: &LossStats) {
        let add_all = |acc: &mut Vec<f64>, xs: &[f64]| {
            acc.resize(xs.len().max(acc.len()), 0.0);
            for (a, x) in acc.iter_mut().zip(xs) {
                *a += x;
            }
        };
        self.total += other.total;
        add_all(&mut self.policy, &other.policy);
        add_all(&mut self.value, &other.value);
        add_all(&mut self.reward, &other.reward);
        self.entropy += other.entropy;
        self.approx_kl += other.approx_kl;
        self.clip_fraction += other.clip_fraction;
    }
}

/// What one update did.
#[derive(Clone, Debug, Default)]
pub struct UpdateReport {
    pub loss: LossStats,
    pub grad_norm: f64,
    pub explained_variance: f64,
    pub gradient_steps: usize,
    /// Of those, the steps skipped because their gradient was not finite.
    pub skipped_steps: usize,
    pub targets_seconds: f64,
    pub update_seconds: f64,
    /// The std rewards of the next version are divided by.
    pub reward_scale: f64,
    /// What `update_threads = 0` chose, in the update where it chose.
    pub thread_choice: Option<ThreadChoice>,
}

/// One test policy's returns at one point of training.
#[derive(Clone, Debug)]
pub struct Evaluation {
    pub policy: &'static str,
    pub global_step: u64,
    pub episodes: usize,
    pub mean: f64,
    pub std: f64,
}

/// What one iteration did, for logs and progress output.
#[derive(Clone, Debug)]
pub struct IterationReport {
    pub iteration: u64,
    pub iterations: u64,
    pub global_step: u64,
    pub total_steps: u64,
    pub wall_seconds: f64,
    /// Environment steps per second over this iteration (collection and update).
    pub sps: f64,
    pub episodes: Vec<(u64, Episode)>,
    /// Mean return of the last (up to) 100 finished episodes.
    pub recent_return: Option<f64>,
    pub learning_rate: f64,
    pub loss: LossStats,
    pub explained_variance: f64,
    pub grad_norm: f64,
    pub reward_scale: f64,
    /// Seconds spent collecting, computing targets, and in the K epochs of updates.
    pub collect_seconds: f64,
    pub targets_seconds: f64,
    pub update_seconds: f64,
    /// Gradient steps taken this iteration.
    pub gradient_steps: usize,
    /// Of those, the steps skipped because their gradient was not finite.
    pub skipped_steps: usize,
    /// What `update_threads = 0` chose, in the iteration where it chose.
    pub thread_choice: Option<ThreadChoice>,
}
