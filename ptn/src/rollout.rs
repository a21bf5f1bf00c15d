//! A uniformly random policy on N environments of one task: the quickest check that a task
//! runs, and a measure of how fast the environments step.

use ptn_process::out;
use std::time::Instant;

use anyhow::Result;
use clap::Parser;
use ptn_tasks::{Assets, TaskId, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Parser)]
pub struct Args {
    /// Task, as Gymnasium names it (e.g. Hopper-v4).
    #[arg(long, value_parser = ptn_tasks::TaskId::parse)]
    env: TaskId,
    /// Episodes to finish before stopping.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    episodes: u64,
    /// Environments stepped together.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=4096))]
    num_envs: u64,
    /// Seed of the environments (environment i gets seed + i) and of the actions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(args: Args) -> Result<()> {
    let assets = Assets::locate()?;
    let mut envs = VecEnv::new(args.env, args.num_envs as usize, args.seed, &assets)?;
    let (low, high) = envs.action_bounds();
    let (low, high) = (low.to_vec(), high.to_vec());
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ 0x05ee_dac7_10a5);
    let mut actions = vec![0.0; envs.num_envs() * envs.act_dim()];
    out!(
        "{}: random policy, {} environment(s), seed {}",
        args.env,
        args.num_envs,
        args.seed
    )?;

    let start = Instant::now();
    let mut steps = 0u64;
    let mut returns = Vec::new();
    while (returns.len() as u64) < args.episodes {
        for (slot, (lo, hi)) in actions.iter_mut().zip(low.iter().zip(&high).cycle()) {
            *slot = rng.random_range(*lo..=*hi);
        }
        envs.step(&actions)?;
        steps += envs.num_envs() as u64;
        for episode in envs.take_episodes() {
            if returns.len() as u64 == args.episodes {
                break;
            }
            returns.push(episode.total_reward);
            out!(
                "episode {:>4}  return {:>10.3}  length {:>4}  ended by {}",
                returns.len(),
                episode.total_reward,
                episode.length,
                if episode.truncated {
                    "time limit"
                } else {
                    "termination"
                },
            )?;
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let mean = returns.iter().sum::<f64>() / returns.len() as f64;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / returns.len() as f64;
    out!(
        "{} episodes: mean return {:.3} ± {:.3}; {} steps in {:.2} s ({:.0} steps/s)",
        returns.len(),
        mean,
        var.sqrt(),
        steps,
        seconds,
        steps as f64 / seconds
    )?;
    Ok(())
}
