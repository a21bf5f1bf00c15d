//! Running statistics for PPO2-style preprocessing: observations normalised by running
//! mean/variance and clipped; rewards divided by the running std of the discounted return.
//! Both are part of the weights actors and evaluators receive.

use serde::{Deserialize, Serialize};

/// Mean and variance of a stream of vectors, merged batch by batch (Chan et al.), as in
/// OpenAI baselines' `RunningMeanStd`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningMeanStd {
    pub fn new(dim: usize) -> Self {
        // The tiny prior count keeps the first division finite, as baselines does.
        RunningMeanStd {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Statistics of `rows` samples laid out row-major in `batch` (count = rows).
    pub fn of_batch(batch: &[f64], rows: usize) -> Self {
        let dim = batch.len() / rows.max(1);
        let n = rows as f64;
        let mut mean = vec![0.0; dim];
        let mut var = vec![0.0; dim];
        for j in 0..dim {
            let column = batch.iter().skip(j).step_by(dim);
            mean[j] = column.clone().sum::<f64>() / n;
            var[j] = column.map(|x| (x - mean[j]).powi(2)).sum::<f64>() / n;
        }
        RunningMeanStd {
            mean,
            var,
            count: n,
        }
    }

    /// Folds in another set of statistics (Chan et al.'s parallel update).
    pub fn merge(&mut self, other: &RunningMeanStd) {
        if other.count == 0.0 {
            return;
        }
        let total = self.count + other.count;
        for j in 0..self.dim() {
            let delta = other.mean[j] - self.mean[j];
            let m2 = self.var[j] * self.count
                + other.var[j] * other.count
                + delta * delta * self.count * other.count / total;
            self.mean[j] += delta * other.count / total;
            self.var[j] = m2 / total;
        }
        self.count = total;
    }

    /// Folds in `rows` samples laid out row-major in `batch`.
    pub fn update_batch(&mut self, batch: &[f64], rows: usize) {
        self.merge(&RunningMeanStd::of_batch(batch, rows));
    }
}

/// Observation normaliser: `clip((x − mean) / sqrt(var + 1e-8), ±clip)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsNormalizer {
    pub stats: RunningMeanStd,
    pub clip: f64,
    pub enabled: bool,
}

impl ObsNormalizer {
    pub fn new(dim: usize, clip: f64, enabled: bool) -> Self {
        ObsNormalizer {
            stats: RunningMeanStd::new(dim),
            clip,
            enabled,
        }
    }

    /// Normalises `rows` raw observations into `out` (as f32 for the network).
    pub fn normalize(&self, raw: &[f64], out: &mut [f32]) {
        let dim = self.stats.dim();
        for (i, (x, y)) in raw.iter().zip(out.iter_mut()).enumerate() {
            *y = if self.enabled {
                let j = i % dim;
                ((x - self.stats.mean[j]) / (self.stats.var[j] + 1e-8).sqrt())
                    .clamp(-self.clip, self.clip) as f32
            } else {
                *x as f32
            };
        }
    }
}

/// Reward scaler of one collector: divides rewards by the std of the discounted return
/// (baselines' `VecNormalize` scale), clipped to ±clip, and records each environment's
/// discounted return (restarted at episode ends) so that the learner can update that std.
/// The std is the published statistics', or, `per_step`, theirs with every return since
/// folded in, each before its step's rewards are scaled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardScaler {
    pub returns: Vec<f64>,
    /// The discounted returns seen since the last [`RewardScaler::take_returns`].
    pub seen: Vec<f64>,
    /// The return statistics the scale is computed from.
    pub stats: RunningMeanStd,
    pub per_step: bool,
    pub gamma: f64,
    pub clip: f64,
    pub enabled: bool,
}

impl RewardScaler {
    pub fn new(num_envs: usize, gamma: f64, clip: f64, enabled: bool, per_step: bool) -> Self {
        RewardScaler {
            returns: vec![0.0; num_envs],
            seen: Vec::new(),
            stats: RunningMeanStd::new(1),
            per_step,
            gamma,
            clip,
            enabled,
        }
    }

    /// The scale for return statistics `stats` (as the learner keeps them).
    pub fn std_of(stats: &RunningMeanStd) -> f64 {
        (stats.var[0] + 1e-8).sqrt()
    }

    /// Scales one step's rewards of every environment; `done[i]` restarts environment i's return.
    pub fn scale(&mut self, rewards: &[f64], done: &[bool], out: &mut [f32]) {
        if !self.enabled {
            for (y, r) in out.iter_mut().zip(rewards) {
                *y = *r as f32;
            }
            return;
        }
        for (ret, r) in self.returns.iter_mut().zip(rewards) {
            *ret = *ret * self.gamma + r;
        }
        self.seen.extend_from_slice(&self.returns);
        if self.per_step {
            self.stats.update_batch(&self.returns, self.returns.len());
        }
        let std = Self::std_of(&self.stats);
        for (y, r) in out.iter_mut().zip(rewards) {
            *y = (r / std).clamp(-self.clip, self.clip) as f32;
        }
        for (ret, d) in self.returns.iter_mut().zip(done) {
            if *d {
                *ret = 0.0;
            }
        }
    }

    /// Statistics of the discounted returns seen since the last call.
    pub fn take_returns(&mut self) -> RunningMeanStd {
        let seen = std::mem::take(&mut self.seen);
        if seen.is_empty() {
            return RunningMeanStd {
                mean: vec![0.0],
                var: vec![0.0],
                count: 0.0,
            };
        }
        RunningMeanStd::of_batch(&seen, seen.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_stats_match_the_batch_statistics() {
        let data: Vec<f64> = (0..40).map(|i| ((i * 7919) % 101) as f64 / 10.0).collect();
        let mut rms = RunningMeanStd::new(2);
        rms.update_batch(&data[..10], 5);
        rms.update_batch(&data[10..], 15);
        for j in 0..2 {
            let column: Vec<f64> = data.iter().skip(j).step_by(2).copied().collect();
            let mean = column.iter().sum::<f64>() / 20.0;
            let var = column.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 20.0;
            assert!(
                (rms.mean[j] - mean).abs() < 1e-4,
                "{} vs {mean}",
                rms.mean[j]
            );
            assert!((rms.var[j] - var).abs() < 1e-3, "{} vs {var}", rms.var[j]);
        }
    }

    #[test]
    fn observations_are_centred_scaled_and_clipped() {
        let mut norm = ObsNormalizer::new(1, 2.0, true);
        norm.stats = RunningMeanStd {
            mean: vec![1.0],
            var: vec![4.0],
            count: 10.0,
        };
        let mut out = [0.0f32; 3];
        norm.normalize(&[3.0, 1.0, 100.0], &mut out);
        assert!(
            (out[0] - 1.0).abs() < 1e-6 && out[1] == 0.0 && out[2] == 2.0,
            "{out:?}"
        );
    }

    #[test]
    fn reward_scale_uses_the_published_std_and_records_discounted_returns() {
        let mut scaler = RewardScaler::new(1, 0.5, 10.0, true, false);
        scaler.stats.var = vec![4.0 - 1e-8];
        let mut out = [0.0f32];
        scaler.scale(&[1.0], &[false], &mut out);
        assert_eq!(out[0], 0.5);
        scaler.scale(&[1.0], &[true], &mut out);
        // Returns seen: 1, then 1·0.5 + 1 = 1.5; the episode ended, so the next starts at 0.
        assert_eq!(scaler.returns, vec![0.0]);
        let stats = scaler.take_returns();
        assert_eq!(
            (stats.count, stats.mean[0], stats.var[0]),
            (2.0, 1.25, 0.0625)
        );
        assert_eq!(scaler.take_returns().count, 0.0, "handed out once");
        assert_eq!(
            scaler.stats.count, 1e-4,
            "the published statistics stay as they were"
        );
    }

    #[test]
    fn per_step_scale_folds_each_return_in_before_scaling() {
        let mut scaler = RewardScaler::new(2, 0.5, 100.0, true, true);
        let published = RunningMeanStd {
            mean: vec![0.0],
            var: vec![1.0],
            count: 2.0,
        };
        scaler.stats = published.clone();
        let mut out = [0.0f32; 2];
        scaler.scale(&[1.0, 3.0], &[false, true], &mut out);
        // Returns 1 and 3 folded into (mean 0, var 1, 2 samples): mean 1, var 2, 4 samples.
        assert_eq!(
            (
                scaler.stats.mean[0],
                scaler.stats.var[0],
                scaler.stats.count
            ),
            (1.0, 2.0, 4.0)
        );
        let std = (2.0f64 + 1e-8).sqrt();
        assert_eq!(out, [(1.0 / std) as f32, (3.0 / std) as f32]);
        scaler.scale(&[2.0, 4.0], &[false, false], &mut out);
        // The second environment's episode ended, so its return restarted: 1·0.5 + 2 and 4.
        let mut expected = published.clone();
        expected.merge(&RunningMeanStd::of_batch(&[1.0, 3.0, 2.5, 4.0], 4));
        let std = RewardScaler::std_of(&expected) as f32;
        assert!(
            (out[0] - 2.0 / std).abs() < 1e-6 && (out[1] - 4.0 / std).abs() < 1e-6,
            "{out:?} against a std of {std}"
        );
        // The learner, folding the returns the segment carries into the published statistics,
        // ends where the collector did.
        let mut learner = published;
        learner.merge(&scaler.take_returns());
        for (a, b) in [
            (learner.mean[0], scaler.stats.mean[0]),
            (learner.var[0], scaler.stats.var[0]),
            (learner.count, scaler.stats.count),
        ] {
            assert!((a - b).abs() < 1e-12, "{a} against {b}");
        }
    }

    #[test]
    fn merging_batches_equals_one_batch() {
        let data: Vec<f64> = (0..12).map(|i| (i * i) as f64 * 0.1).collect();
        let mut parts = RunningMeanStd::of_batch(&data[..4], 4);
        parts.merge(&RunningMeanStd::of_batch(&data[4..], 8));
        let whole = RunningMeanStd::of_batch(&data, 12);
        assert!(
            (parts.mean[0] - whole.mean[0]).abs() < 1e-12
                && (parts.var[0] - whole.var[0]).abs() < 1e-12
        );
    }
}
