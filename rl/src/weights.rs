//! Weights as the learner publishes them and actors and evaluators load them: the network's
//! variables (`model.<name>`) and the observation normaliser (`obs_norm.mean`, `obs_norm.var`).

use anyhow::{Result, ensure};
use tch::nn;

use crate::checkpoint::{Array, Contents};
use crate::normalize::ObsNormalizer;

pub fn export(vs: &nn::VarStore, obs_norm: &ObsNormalizer) -> Vec<(String, Array)> {
    let mut arrays: Vec<(String, Array)> =
        vs.variables().into_iter().map(|(name, t)| (format!("model.{name}"), Array::from_tensor(&t))).collect();
    arrays.push(("obs_norm.mean".into(), Array::vector(&obs_norm.stats.mean)));
    arrays.push(("obs_norm.var".into(), Array::vector(&obs_norm.stats.var)));
    arrays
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
    let mean = contents.get("obs_norm.mean")?.as_f64();
    let var = contents.get("obs_norm.var")?.as_f64();
    ensure!(
        mean.len() == obs_norm.stats.dim() && var.len() == mean.len(),
        "weights' normaliser has {} entries, the task's observation {}",
        mean.len(),
        obs_norm.stats.dim()
    );
    ensure!(
        mean.iter().chain(&var).all(|x| x.is_finite()) && var.iter().all(|v| *v >= 0.0),
        "weights' normaliser holds non-finite or negative-variance entries"
    );
    tch::no_grad(|| {
        for (mut var, tensor) in pairs {
            var.copy_(&tensor);
        }
    });
    obs_norm.stats.mean = mean;
    obs_norm.stats.var = var;
    Ok(())
}
