//! `ptn train`: PPO, PPN or PTN on one task, in one process, with progress output, logs,
//! checkpoints and the learning curve in a run folder.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use ptn_rl::{Config, IterationReport, RunDir, Trainer};

#[derive(Parser)]
pub struct Args {
    /// Task, as Gymnasium names it.
    #[arg(long)]
    env: Option<String>,
    /// ppo, ppn or ptn.
    #[arg(long)]
    algo: Option<String>,
    /// Training depth d (ppn, ptn).
    #[arg(long)]
    depth: Option<usize>,
    #[arg(long)]
    seed: Option<u64>,
    /// Environment steps of the run (total_steps).
    #[arg(long)]
    steps: Option<u64>,
    /// TOML file of settings (see `ptn train --print-config` for every key and its default).
    #[arg(long, value_parser = crate::existing_file)]
    config: Option<PathBuf>,
    /// Override one setting, `key=value` (repeatable), e.g. `--set learning_rate=1e-4`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Folder of this run (default: a new folder under --runs).
    #[arg(long, conflicts_with = "resume")]
    run_dir: Option<PathBuf>,
    /// Where new run folders go.
    #[arg(long, default_value = "runs")]
    runs: PathBuf,
    /// Continue the run in this folder from its latest checkpoint (--set may extend total_steps).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Print the resolved configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

impl Args {
    /// `--set` overrides, then the dedicated flags, which win.
    fn overrides(&self) -> Vec<String> {
        let mut all = self.overrides.clone();
        let flags = [
            ("env", self.env.as_ref().map(|v| format!("\"{v}\""))),
            ("algo", self.algo.as_ref().map(|v| format!("\"{v}\""))),
            ("depth", self.depth.map(|v| v.to_string())),
            ("seed", self.seed.map(|v| v.to_string())),
            ("total_steps", self.steps.map(|v| v.to_string())),
        ];
        all.extend(flags.into_iter().filter_map(|(k, v)| v.map(|v| format!("{k}={v}"))));
        all
    }
}

pub fn run(args: Args) -> Result<()> {
    let mut trainer = match &args.resume {
        Some(dir) => {
            let trainer = Trainer::resume(RunDir::open(dir)?, &args.overrides())?;
            eprintln!(
                "resuming {} at iteration {}, step {}",
                dir.display(),
                trainer.iteration(),
                trainer.global_step()
            );
            trainer
        }
        None => {
            let cfg = Config::load(args.config.as_deref(), &args.overrides())?;
            if args.print_config {
                print!("{}", cfg.to_toml());
                return Ok(());
            }
            let run = match &args.run_dir {
                Some(dir) => RunDir::create(dir)?,
                None => RunDir::create_under(&args.runs, &cfg)?,
            };
            Trainer::new(cfg, run)?
        }
    };
    let cfg = trainer.cfg.clone();
    let depth = if cfg.algo == ptn_rl::Algo::Ppo { String::new() } else { format!("depth {}, ", cfg.depth) };
    eprintln!(
        "training {} on {} ({depth}seed {}) for {} steps → {}",
        cfg.algo.to_string().to_uppercase(),
        cfg.env,
        cfg.seed,
        cfg.total_steps,
        trainer.run_dir().path().display()
    );

    let interactive = std::io::stderr().is_terminal();
    let bar = ProgressBar::new(cfg.iterations() * cfg.steps_per_iteration as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} steps | {msg} | ETA {eta}")
            .expect("valid template"),
    );
    bar.set_position(trainer.global_step());
    if !interactive {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let line = |r: &IterationReport| {
        let recent = r.recent_return.map_or("-".into(), |x| format!("{x:.1}"));
        format!("iter {}/{} | {:.0} SPS | recent return {recent}", r.iteration, r.iterations, r.sps)
    };
    trainer.train(|r| {
        bar.set_position(r.global_step);
        bar.set_message(line(r));
        // Without a terminal, a line every 10 iterations (and the last) shows progress in logs.
        if !interactive && (r.iteration % 10 == 0 || r.iteration == r.iterations) {
            eprintln!("{} | step {}/{} | {:.0} s", line(r), r.global_step, r.total_steps, r.wall_seconds);
        }
    })?;
    bar.finish_and_clear();
    let returns = trainer.run_dir().episode_returns()?;
    let last: Vec<f64> = returns.iter().rev().take(100).map(|(_, r)| *r).collect();
    let mean = last.iter().sum::<f64>() / last.len().max(1) as f64;
    println!(
        "done: {} steps; mean return of the last {} episodes {:.1}; run folder {}",
        trainer.global_step(),
        last.len(),
        mean,
        trainer.run_dir().path().display()
    );
    Ok(())
}
