//! The research harness: benchmarks of every part against its peers and its limits
//! (`ptn bench …`), the paper's comparison grid (`ptn reproduce`) and planning tables
//! (`ptn experiment`), with the paper's own numbers to set beside ours. Linked into the
//! `ptn` command by its default `lab` feature; the service image leaves it out.

mod bench_distributed;
mod bench_evaluator;
mod bench_ingest;
mod bench_learner;
mod bench_limits;
pub mod bench_peer;
mod bench_tasks;
mod claims;
mod compare;
mod experiment;
mod paper;
mod reproduce;

use clap::Subcommand;

/// The harness's subcommands, flattened into `ptn`'s own.
#[derive(Subcommand)]
#[allow(clippy::large_enum_variant)] // parsed once
pub enum Command {
    /// The paper's planning tables (1: π–Q correlation, 2: branching and backup) for a model.
    Experiment(experiment::Args),
    /// Learning curves of several runs on one figure (seeds of one setting as mean ± std,
    /// one panel a task) and their final returns.
    Compare(compare::Args),
    /// The paper's comparison grid (algorithms × tasks × seeds), resumable, with a report and
    /// figures beside the paper's numbers.
    Reproduce(reproduce::Args),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Single-thread env steps/s of each task against raw `mj_step`/s of the same model.
    Tasks(bench_tasks::Args),
    /// Learner cost: iteration phases, gradient steps/s and samples/s per algorithm.
    Learner(bench_learner::Args),
    /// Evaluator `Act` latency (p50/p99) and throughput, model-free against tree planning.
    Evaluator(bench_evaluator::Args),
    /// Segment transfer over gRPC, end-to-end SPS with local actors, peak memory per process.
    Distributed(bench_distributed::Args),
    /// Stable-Baselines3 PPO against our PPO and PTN on Hopper-v4: SPS and ratios.
    Peer(bench_peer::Args),
    /// This machine's limits (GEMM at the layer shapes, raw mj_step, loopback gRPC) and the
    /// figures beside them.
    Limits(bench_limits::Args),
    /// How far one learner scales out: segments from N concurrent actor streams (gRPC and
    /// shared memory) into a learner process: accepted segments/s, upload latency, the
    /// learner's CPU and memory, and how many actors that feeds.
    Ingest(bench_ingest::Args),
    /// The learner process `bench ingest` starts.
    #[command(hide = true)]
    IngestLearner(bench_ingest::LearnerArgs),
}

/// The distinct values among `values`, sorted.
pub(crate) fn distinct<T: Ord>(values: impl Iterator<Item = T>) -> Vec<T> {
    let mut values: Vec<T> = values.collect();
    values.sort_unstable();
    values.dedup();
    values
}

/// Runs one of the harness's subcommands.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Experiment(args) => experiment::run(args),
        Command::Reproduce(args) => reproduce::run(args),
        Command::Compare(args) => compare::run(args),
        Command::Bench(BenchCommand::Tasks(args)) => bench_tasks::run(args),
        Command::Bench(BenchCommand::Learner(args)) => bench_learner::run(args),
        Command::Bench(BenchCommand::Evaluator(args)) => bench_evaluator::run(args),
        Command::Bench(BenchCommand::Distributed(args)) => bench_distributed::run(args),
        Command::Bench(BenchCommand::Peer(args)) => bench_peer::run(args),
        Command::Bench(BenchCommand::Limits(args)) => bench_limits::run(args),
        Command::Bench(BenchCommand::Ingest(args)) => bench_ingest::run(args),
        Command::Bench(BenchCommand::IngestLearner(args)) => bench_ingest::serve_learner(args),
    }
}
