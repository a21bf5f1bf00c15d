//! Weights as the learner publishes them and actors and evaluators load them: the network's
//! variables (`model.<name>`), the observation normaliser (`obs_norm.mean`, `obs_norm.var`,
//! `obs_norm.count`) and the return statistics that scale rewards (`return_norm.*`).

use anyhow::{Result, ensure};
use tch::nn;

use crate::checkpoint::{Array, Contents};
use ptn_segment::normalize::{ObsNormalizer, RunningMeanStd};

pub fn export(
    vs: &nn::VarStore,
    obs_stats: &RunningMeanStd,
    return_stats: &RunningMeanStd,
) -> Vec<(String, Array)> {
    let mut arrays: Vec<(String, Array)> = vs
        .variables()
        .into_iter()
        .map(|(name, t)| (format!("model.{name}"), Array::from_tensor(&t)))
        .collect();
    for (prefix, stats) in [("obs_norm", obs_stats), ("return_norm", return_stats)] {
        arrays.push((format!("{prefix}.mean"), Array::vector(&stats.mean)));
        arrays.push((format!("{prefix}.var"), Array::vector(&stats.var)));
        arrays.push((format!("{prefix}.count"), Array::vector(&[stats.count])));
    }
    arrays
}

/// Statistics saved under `prefix` (`obs_norm` or `return_norm`), checked for width `dim`.
pub fn stats(contents: &Contents, prefix: &str, dim: usize) -> Result<RunningMeanStd> {
    let mean = contents.get(&format!("{prefix}.mean"))?.as_f64();
    let var = contents.get(&format!("{prefix}.var"))?.as_f64();
    let count = contents.get(&format!("{prefix}.count"))?.as_f64();
    ensure!(
        mean.len() == dim && var.len() == dim && count.len() == 1,
        "weights' {prefix} has {} entries, expected {dim}",
        mean.len()
    );
    ensure!(
        mean.iter().chain(&var).chain(&count).all(|x| x.is_finite())
            && var.iter().chain(&count).all(|v| *v >= 0.0),
        "weights' {prefix} holds non-finite or negative entries"
    );
    Ok(RunningMeanStd {
        mean,
        var,
        count: count[0],
    })
}

/// Copies saved weights into `vs` and `obs_norm`, checking every name and shape first.
pub fn import(vs: &nn::VarStore, obs_norm: &mut ObsNormalizer, contents: &Contents) -> Result<()> {
    let mut pairs = Vec::new();
    for (name, var) in vs.variables() {
        let tensor = contents.get(&format!("model.{name}"))?.to_tensor();
        ensure!(
            tensor.size() == var.size(),
            "weights array model.{name} has shape {:?}, the network {:?}",
            tensor.size(),
            var.size()
        );
        ensure!(
            bool::try_from(tensor.isfinite().all()).unwrap_or(false),
            "weights array model.{name} holds NaN or infinite values"
        );
        pairs.push((var, tensor));
    }
    let obs_stats = stats(contents, "obs_norm", obs_norm.stats.dim())?;
    tch::no_grad(|| {
        for (mut var, tensor) in pairs {
            var.copy_(&tensor);
        }
    });
    obs_norm.stats = obs_stats;
    Ok(())
}
