//! `ptn render`: fresh episodes of a trained policy drawn offscreen into a GIF, an MP4 or PNG
//! frames (the work is `ptn_render`'s).

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Parser;
use ptn_process::out;

use crate::eval::PolicyArgs;

/// Leaves of one step's tree at most (b^d).
const MAX_LEAVES: u128 = 1 << 16;

#[derive(Parser)]
pub struct Args {
    /// A run folder (its latest checkpoint), a checkpoint or a model-zoo entry.
    #[arg(long)]
    weights: PathBuf,
    /// `.gif`, `.mp4` (needs ffmpeg) or a folder for PNG frames.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    policy: PolicyArgs,
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100))]
    episodes: u64,
    /// Seed of the episodes' reset noise and of the policy's samples.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Frames per second of the video (every k-th step is drawn).
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    /// Steps per episode at most (the tasks' own limit is 1000).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=1000))]
    max_steps: u64,
}

pub fn run(args: Args) -> Result<()> {
    crate::stop_on_signals();
    let agent = ptn_plan::agent::Agent::load(&args.weights)?;
    let policy = args.policy.to_local(agent.cfg.gamma)?;
    if let ptn_plan::agent::TestPolicy::Tree(params) = &policy {
        if !agent.can_plan() {
            bail!(
                "--policy tree: {} weights have no transition model to plan with; use --policy mean or sample",
                agent.cfg.algo
            );
        }
        // One observation a step: the evaluator's per-call bound on leaves is ample.
        if params.depth == 0 || params.branches == 0 || params.leaves() > MAX_LEAVES {
            bail!(
                "--depth {} --branches {}: both must be at least 1 and branches^depth at most {MAX_LEAVES}",
                params.depth,
                params.branches
            );
        }
    }
    let label = format!(
        "{} {} {}",
        agent.cfg.env,
        agent.cfg.algo,
        args.policy.label()
    );
    let options = ptn_render::Options {
        episodes: args.episodes as usize,
        seed: args.seed,
        width: args.width,
        height: args.height,
        fps: args.fps,
        max_steps: args.max_steps as usize,
    };
    let rendered = ptn_render::render(&agent, &policy, &label, &options, &args.out, || {
        out!(
            "rendering {} episode(s) of {label} into {}",
            args.episodes,
            args.out.display()
        )?;
        Ok(())
    })?;
    if let Some(limit) = &rendered.limit {
        ptn_process::note!(
            "note: --fps {}: the video plays at {:.1} fps, as {limit}",
            args.fps,
            rendered.fps
        );
    }
    for (i, e) in rendered.episodes.iter().enumerate() {
        out!(
            "episode {}: return {:.1} in {} steps, {} frames",
            i + 1,
            e.total_reward,
            e.length,
            e.frames
        )?;
    }
    out!("wrote {} at {:.1} fps", args.out.display(), rendered.fps)?;
    Ok(())
}
