//! `ptn`: the one command of the PTN system: training, random-policy rollouts, step-by-step
//! traces for cross-checking against Gymnasium, and benchmarks.

mod bench_learner;
mod bench_tasks;
mod rollout;
mod trace;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// mimalloc serves every allocation of the process, libtorch's C++ ones included (the crate
/// overrides `malloc`/`free`): the many small tensors of a training step allocate and free
/// several times faster than with glibc's allocator.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
use ptn_tasks::TaskId;

#[derive(Parser)]
#[command(name = "ptn", version, about = "Policy Tree Network on MuJoCo tasks")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train PPO, PPN or PTN on one task (one process, local environments).
    Train(train::Args),
    /// Run a uniformly random policy and print episode returns and steps/s.
    Rollout(rollout::Args),
    /// Step a task through a CSV of actions and write one CSV row per step.
    Trace(trace::Args),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Single-thread env steps/s of each task against raw `mj_step`/s of the same model.
    Tasks(bench_tasks::Args),
    /// Learner cost: iteration phases, gradient steps/s and samples/s per algorithm.
    Learner(bench_learner::Args),
}

/// Parses a Gymnasium task name; the error lists the known ones.
pub(crate) fn parse_task(name: &str) -> Result<TaskId, String> {
    name.parse::<TaskId>().map_err(|err| err.to_string())
}

/// A path argument that must name an existing file.
pub(crate) fn existing_file(path: &str) -> Result<PathBuf, String> {
    let path = PathBuf::from(path);
    if path.is_file() { Ok(path) } else { Err(format!("no such file: {}", path.display())) }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Train(args) => train::run(args),
        Command::Rollout(args) => rollout::run(args),
        Command::Trace(args) => trace::run(args),
        Command::Bench(BenchCommand::Tasks(args)) => bench_tasks::run(args),
        Command::Bench(BenchCommand::Learner(args)) => bench_learner::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("ptn: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
