//! How much the task layer costs over the physics it drives: single-thread environment
//! steps/s of each task against raw `mj_step`/s of the same model, replaying the same actions
//! and the same resets so both simulate exactly the same trajectory.

use ptn_process::out;
use std::time::Instant;

use anyhow::Result;
use clap::Parser;
use mujoco_rs::prelude::*;
use ptn_tasks::{Assets, Env, TaskId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Parser)]
pub struct Args {
    /// Tasks to measure (all eight when none is given).
    #[arg(long = "env", value_parser = ptn_tasks::TaskId::parse)]
    tasks: Vec<TaskId>,
    /// Environment steps per measurement.
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u64).range(100..))]
    steps: u64,
    /// Measurements per task; the fastest counts.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..=100))]
    repeats: u64,
}

/// A run of random actions with the episode ends the task produced on them.
pub(crate) struct Schedule {
    actions: Vec<Vec<f64>>,
    /// (step index after which the episode ended, the state the next episode started in)
    resets: Vec<(usize, Vec<f64>, Vec<f64>)>,
    start: (Vec<f64>, Vec<f64>),
}

pub fn run(args: Args) -> Result<()> {
    let assets = Assets::locate()?;
    let tasks = if args.tasks.is_empty() {
        TaskId::ALL.to_vec()
    } else {
        args.tasks.clone()
    };
    out!(
        "single thread, {} env steps per run, best of {}, random actions (uniform in the box)",
        args.steps,
        args.repeats
    )?;
    out!(
        "{:<26} {:>14} {:>14} {:>16} {:>10}",
        "task",
        "env steps/s",
        "mj_step/s",
        "physics steps/s",
        "overhead"
    )?;
    for task in tasks {
        let mut env = Env::open(task, &assets, 0)?;
        let schedule = record(&mut env, args.steps as usize)?;
        let mut env_seconds = f64::INFINITY;
        let mut raw_seconds = f64::INFINITY;
        for _ in 0..args.repeats {
            env_seconds = env_seconds.min(time_env(&mut env, &schedule)?);
            raw_seconds = raw_seconds.min(time_raw(&assets, task, &schedule)?);
        }
        let steps = args.steps as f64;
        let frame_skip = task.frame_skip() as f64;
        out!(
            "{:<26} {:>14.0} {:>14.0} {:>16.0} {:>9.1}%",
            task.name(),
            steps / env_seconds,
            steps * frame_skip / raw_seconds,
            steps / raw_seconds,
            100.0 * (env_seconds / raw_seconds - 1.0),
        )?;
    }
    out!("physics steps/s: env-step equivalents of raw mj_step (frame skip steps each);")?;
    out!("overhead: extra time of the task over that raw physics (target <= 10%)")?;
    Ok(())
}

pub(crate) fn record(env: &mut Env, steps: usize) -> Result<Schedule> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let actions: Vec<Vec<f64>> = (0..steps)
        .map(|_| {
            env.action_low()
                .iter()
                .zip(env.action_high())
                .map(|(lo, hi)| rng.random_range(*lo..=*hi))
                .collect()
        })
        .collect();
    let mut obs = vec![0.0; env.obs_dim()];
    env.reseed(0);
    env.reset(&mut obs);
    let start = (env.qpos().to_vec(), env.qvel().to_vec());
    let mut resets = Vec::new();
    for (i, action) in actions.iter().enumerate() {
        let step = env.step(action, &mut obs)?;
        if step.terminated || step.truncated {
            env.reset(&mut obs);
            resets.push((i, env.qpos().to_vec(), env.qvel().to_vec()));
        }
    }
    Ok(Schedule {
        actions,
        resets,
        start,
    })
}

fn time_env(env: &mut Env, schedule: &Schedule) -> Result<f64> {
    let mut obs = vec![0.0; env.obs_dim()];
    env.reseed(0);
    env.reset(&mut obs);
    let started = Instant::now();
    for action in &schedule.actions {
        let step = env.step(action, &mut obs)?;
        if step.terminated || step.truncated {
            env.reset(&mut obs);
        }
    }
    Ok(started.elapsed().as_secs_f64())
}

pub(crate) fn time_raw(assets: &Assets, task: TaskId, schedule: &Schedule) -> Result<f64> {
    let model = assets.load(task)?;
    let mut data = MjData::new(&*model);
    let set = |data: &mut MjData<&MjModel>, qpos: &[f64], qvel: &[f64]| {
        data.qpos_mut().copy_from_slice(qpos);
        data.qvel_mut().copy_from_slice(qvel);
        data.forward();
    };
    set(&mut data, &schedule.start.0, &schedule.start.1);
    let mut resets = schedule.resets.iter().peekable();
    let started = Instant::now();
    for (i, action) in schedule.actions.iter().enumerate() {
        data.ctrl_mut().copy_from_slice(action);
        for _ in 0..task.frame_skip() {
            data.step();
        }
        if let Some((_, qpos, qvel)) = resets.next_if(|(at, _, _)| *at == i) {
            data.reset();
            set(&mut data, qpos, qvel);
        }
    }
    Ok(started.elapsed().as_secs_f64())
}
