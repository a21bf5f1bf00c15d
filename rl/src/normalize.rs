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
        RunningMeanStd { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Folds in one sample.
    pub fn update(&mut self, x: &[f64]) {
        self.update_batch(x, 1);
    }

    /// Folds in `rows` samples laid out row-major in `batch`.
    pub fn update_batch(&mut self, batch: &[f64], rows: usize) {
        let dim = self.dim();
        debug_assert_eq!(batch.len(), rows * dim);
        let n = rows as f64;
        let total = self.count + n;
        for j in 0..dim {
            let column = batch.iter().skip(j).step_by(dim);
            let batch_mean = column.clone().sum::<f64>() / n;
            let batch_var = column.map(|x| (x - batch_mean).powi(2)).sum::<f64>() / n;
            let delta = batch_mean - self.mean[j];
            let m2 = self.var[j] * self.count + batch_var * n + delta * delta * self.count * n / total;
            self.mean[j] += delta * n / total;
            self.var[j] = m2 / total;
        }
        self.count = total;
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
        ObsNormalizer { stats: RunningMeanStd::new(dim), clip, enabled }
    }

    /// Normalises `rows` raw observations into `out` (as f32 for the network).
    pub fn normalize(&self, raw: &[f64], out: &mut [f32]) {
        let dim = self.stats.dim();
        for (i, (x, y)) in raw.iter().zip(out.iter_mut()).enumerate() {
            *y = if self.enabled {
                let j = i % dim;
                ((x - self.stats.mean[j]) / (self.stats.var[j] + 1e-8).sqrt()).clamp(-self.clip, self.clip) as f32
            } else {
                *x as f32
            };
        }
    }
}

/// Reward scaler: divides rewards by the running std of each environment's discounted return
/// (baselines' `VecNormalize`), clipped to ±clip; the return restarts at episode ends.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardScaler {
    pub stats: RunningMeanStd,
    pub returns: Vec<f64>,
    pub gamma: f64,
    pub clip: f64,
    pub enabled: bool,
}

impl RewardScaler {
    pub fn new(num_envs: usize, gamma: f64, clip: f64, enabled: bool) -> Self {
        RewardScaler { stats: RunningMeanStd::new(1), returns: vec![0.0; num_envs], gamma, clip, enabled }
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
        self.stats.update_batch(&self.returns, self.returns.len());
        let std = (self.stats.var[0] + 1e-8).sqrt();
        for (y, r) in out.iter_mut().zip(rewards) {
            *y = (r / std).clamp(-self.clip, self.clip) as f32;
        }
        for (ret, d) in self.returns.iter_mut().zip(done) {
            if *d {
                *ret = 0.0;
            }
        }
    }

    /// The factor rewards are currently divided by.
    pub fn std(&self) -> f64 {
        if self.enabled { (self.stats.var[0] + 1e-8).sqrt() } else { 1.0 }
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
            assert!((rms.mean[j] - mean).abs() < 1e-4, "{} vs {mean}", rms.mean[j]);
            assert!((rms.var[j] - var).abs() < 1e-3, "{} vs {var}", rms.var[j]);
        }
    }

    #[test]
    fn observations_are_centred_scaled_and_clipped() {
        let mut norm = ObsNormalizer::new(1, 2.0, true);
        norm.stats = RunningMeanStd { mean: vec![1.0], var: vec![4.0], count: 10.0 };
        let mut out = [0.0f32; 3];
        norm.normalize(&[3.0, 1.0, 100.0], &mut out);
        assert!((out[0] - 1.0).abs() < 1e-6 && out[1] == 0.0 && out[2] == 2.0, "{out:?}");
    }

    #[test]
    fn reward_scale_follows_the_discounted_return_and_restarts_at_episode_ends() {
        let mut scaler = RewardScaler::new(1, 0.5, 10.0, true);
        let mut out = [0.0f32];
        scaler.scale(&[1.0], &[false], &mut out);
        scaler.scale(&[1.0], &[true], &mut out);
        // Returns seen: 1, then 1·0.5 + 1 = 1.5; the episode ended, so the next starts at 0.
        assert_eq!(scaler.returns, vec![0.0]);
        let expected_var = 0.0625; // variance of {1, 1.5} (prior count 1e-4 is negligible)
        assert!((scaler.stats.var[0] - expected_var).abs() < 1e-3, "{:?}", scaler.stats);
        assert!((out[0] as f64 - 1.0 / (scaler.stats.var[0] + 1e-8).sqrt()).abs() < 1e-5);
    }
}
