//! What learning costs: per algorithm and number of update threads, the time of an
//! iteration's collection and update on a task, gradient steps/s at the configured minibatch
//! size, samples/s of a full iteration, the wall time that projects to for a run, and the
//! update's speed-up over the first thread count; optionally a whole run, timed.

use ptn_process::out;
use std::time::Instant;

use anyhow::Result;
use clap::Parser;
use ptn_model::{Algo, Config};
use ptn_tasks::TaskId;
use ptn_train::{IterationReport, RunDir, Trainer};

#[derive(Parser)]
pub struct Args {
    /// Task to learn on.
    #[arg(long, default_value = "Hopper-v4", value_parser = ptn_tasks::TaskId::parse)]
    env: TaskId,
    /// Threads of the minibatch step to measure each algorithm with (`update_threads`),
    /// comma-separated; the update's speed-up over the first is printed per algorithm. 0 is
    /// the default, which times 1 thread against 2 on the run's steps and runs on the faster
    /// (its row shows `0→` the count it ran on at the end).
    #[arg(long, value_delimiter = ',', default_value = "1,2,0",
          value_parser = clap::value_parser!(u64).range(0..=64))]
    update_threads: Vec<u64>,
    /// Iterations measured per algorithm (after one warm-up iteration).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=1000))]
    iterations: u64,
    /// Also train PTN (d = 2) for this many steps (one 2 048-step iteration at least) with
    /// the default settings and time it; the run folder is kept under --runs.
    #[arg(long, value_parser = clap::value_parser!(u64).range(2048..))]
    full_run: Option<u64>,
    /// Where the full run's folder goes.
    #[arg(long, default_value = "runs", requires = "full_run")]
    runs: std::path::PathBuf,
}

/// The middle of `xs` (the upper one of an even count).
pub fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// A one-process trainer of `cfg` in `dir`, its first (warm-up) iteration done.
pub fn warm_trainer(cfg: Config, dir: &std::path::Path) -> Result<Trainer> {
    let mut trainer = Trainer::new(cfg, RunDir::create(dir)?)?;
    trainer.iteration_step()?;
    Ok(trainer)
}

/// One algorithm's measured iterations on one update thread count.
pub struct Measured {
    /// The threads its steps ran on (`update_threads = 0`: the count it ran on at the end).
    pub threads: usize,
    pub cfg: Config,
    pub reports: Vec<IterationReport>,
}

impl Measured {
    /// Whether its thread count was the default's timed choice (`update_threads = 0`).
    pub fn chose(&self) -> bool {
        self.cfg.update_threads == 0
    }

    /// Its thread count, as a row shows it: `0→N` for the default's choice of N.
    pub fn label(&self) -> String {
        if self.chose() {
            format!("0→{}", self.threads)
        } else {
            self.threads.to_string()
        }
    }

    /// The median milliseconds of one gradient step.
    pub fn step_ms(&self) -> f64 {
        median(
            self.reports
                .iter()
                .map(|r| 1e3 * r.update_seconds / r.gradient_steps as f64)
                .collect(),
        )
    }
}

/// `iterations` iterations after a warm-up of one-process trainers of `algo` at `depth` on
/// `env`, one per update thread count, the trainers taking turns so that a drift in the
/// machine's speed (a shared host's neighbours) falls on all of them alike.
pub fn measure_threads(
    env: TaskId,
    algo: Algo,
    depth: usize,
    threads: &[usize],
    iterations: u64,
) -> Result<Vec<Measured>> {
    let scratch = tempfile::tempdir()?;
    let mut trainers = Vec::new();
    for (i, &threads) in threads.iter().enumerate() {
        let cfg = Config {
            env,
            algo,
            depth,
            total_steps: 2048 * (iterations + 1),
            checkpoint_every: 1_000_000,
            eval_every: 0,
            update_threads: threads,
            ..Config::default()
        };
        let dir = scratch.path().join(format!("{algo}-{depth}-{i}"));
        let trainer = warm_trainer(cfg.clone(), &dir)?;
        // What runs after the warm-up (whose first steps `update_threads = 0` times): PPO's
        // step runs on two threads at most.
        let threads = trainer.update_threads();
        trainers.push((
            trainer,
            Measured {
                threads,
                cfg,
                reports: Vec::new(),
            },
        ));
    }
    for _ in 0..iterations {
        for (trainer, measured) in &mut trainers {
            measured.reports.push(trainer.iteration_step()?);
            measured.threads = trainer.update_threads();
        }
    }
    Ok(trainers.into_iter().map(|(_, m)| m).collect())
}

pub fn run(args: Args) -> Result<()> {
    out!(
        "{}: n = 2048, K = 10, M = 64, one process, torch threads 1; median of {} iterations after a warm-up",
        args.env,
        args.iterations
    )?;
    out!(
        "{:<8} {:>7} {:>11} {:>10} {:>14} {:>13} {:>13} {:>15}",
        "algo",
        "threads",
        "collect s",
        "update s",
        "grad step ms",
        "grad steps/s",
        "samples/s",
        "1M steps (min)"
    )?;
    for (algo, depth) in [
        (Algo::Ppo, 2),
        (Algo::Ppn, 2),
        (Algo::Ptn, 1),
        (Algo::Ptn, 2),
        (Algo::Ptn, 3),
    ] {
        let name = if algo == Algo::Ppo {
            "ppo".to_owned()
        } else {
            format!("{algo} d={depth}")
        };
        let threads: Vec<usize> = args.update_threads.iter().map(|&t| t as usize).collect();
        let measured = measure_threads(args.env, algo, depth, &threads, args.iterations)?;
        let updates = measured
            .iter()
            .map(|m| print_row(&name, m))
            .collect::<Result<Vec<f64>>>()?;
        let (first, base) = (&measured[0], updates[0]);
        let fastest = (measured.iter().zip(&updates))
            .filter(|(m, _)| !m.chose())
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map(|(m, _)| m.threads);
        for (m, update) in measured.iter().zip(&updates).skip(1) {
            let ratio = base / update;
            let on = first.label();
            if m.chose() {
                let fastest = fastest.map_or("none measured".to_owned(), |t| t.to_string());
                out!(
                    "{name}: update_threads = 0 ran on {} thread(s), its update {ratio:.2}× as fast as on {on}; the fastest fixed count here: {fastest}",
                    m.threads
                )?;
            } else {
                out!(
                    "{name}: update on {} threads {ratio:.2}× as fast as on {on}",
                    m.label()
                )?;
            }
        }
    }

    if let Some(steps) = args.full_run {
        // Training alone is timed: periodic evaluation of the test policies is off.
        let cfg = Config {
            env: args.env,
            algo: Algo::Ptn,
            depth: 2,
            total_steps: steps,
            eval_every: 0,
            ..Config::default()
        };
        let run = RunDir::create_under(&args.runs, &cfg)?;
        let mut trainer = Trainer::new(cfg, run)?;
        let started = Instant::now();
        let mut last_print = Instant::now();
        trainer.train(|r| {
            if last_print.elapsed().as_secs() >= 30 {
                ptn_process::note!(
                    "  step {}/{} ({:.0} s)",
                    r.global_step,
                    r.total_steps,
                    started.elapsed().as_secs_f64()
                );
                last_print = Instant::now();
            }
        })?;
        let seconds = started.elapsed().as_secs_f64();
        let returns = trainer.run_dir().episode_returns()?;
        let last: Vec<f64> = returns.iter().rev().take(100).map(|(_, r)| *r).collect();
        out!(
            "full run, PTN d=2 on {}: {} steps in {:.1} s ({:.0} SPS); mean return of the last {} episodes {:.1}; run folder {}",
            args.env,
            trainer.global_step(),
            seconds,
            trainer.global_step() as f64 / seconds,
            last.len(),
            last.iter().sum::<f64>() / last.len().max(1) as f64,
            trainer.run_dir().path().display()
        )?;
    }
    Ok(())
}

/// The medians of one algorithm's measured iterations, as one row; returns the median update
/// seconds.
fn print_row(name: &str, m: &Measured) -> Result<f64> {
    let (threads, reports) = (m.label(), &m.reports);
    let collect = median(reports.iter().map(|r| r.collect_seconds).collect());
    let update = median(reports.iter().map(|r| r.update_seconds).collect());
    let step_ms = m.step_ms();
    let iteration = median(reports.iter().map(|r| 2048.0 / r.sps).collect());
    out!(
        "{:<8} {:>7} {:>11.3} {:>10.3} {:>14.3} {:>13.0} {:>13.0} {:>15.1}",
        name,
        threads,
        collect,
        update,
        step_ms,
        1e3 / step_ms,
        2048.0 / iteration,
        1e6 / 2048.0 * iteration / 60.0
    )?;
    Ok(update)
}
