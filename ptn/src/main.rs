//! `ptn`: the one command of the PTN system: training (one process, or a learner with
//! actors), actors, the evaluator and its client, health checks, random-policy rollouts and
//! step-by-step traces for cross-checking against Gymnasium; with the default `lab` feature
//! also the research harness (`ptn bench`, `ptn reproduce`, `ptn experiment`).

mod eval;
mod health;
mod render;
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

#[derive(Parser)]
#[command(
    name = "ptn",
    version = concat!(env!("CARGO_PKG_VERSION"), " (commit ", env!("PTN_COMMIT"), ")"),
    about = "Policy Tree Network on MuJoCo tasks"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
#[allow(clippy::large_enum_variant)] // parsed once
enum Command {
    /// Train PPO, PPN or PTN on one task (one process, local environments).
    Train(train::Args),
    /// An actor: steps tasks with the behaviour policy and streams segments to a learner
    /// (`ptn train --listen ADDR` or `--actors N`).
    Actor(ptn_actor::Args),
    /// Serve the evaluator (test policies over gRPC) for a checkpoint or a run folder.
    Evaluator(ptn_evaluator::Args),
    /// Query an evaluator: status, act, evaluate.
    Eval(eval::Args),
    /// Exit 0 when a server's gRPC health service reports SERVING (container health checks).
    Health(health::Args),
    /// Render fresh episodes of a trained policy offscreen into a GIF, an MP4 or PNG frames.
    Render(render::Args),
    /// Run a uniformly random policy and print episode returns and steps/s.
    Rollout(rollout::Args),
    /// Step a task through a CSV of actions and write one CSV row per step.
    Trace(trace::Args),
    /// The research harness: benchmarks, the reproduction grid, the paper's planning tables.
    #[cfg(feature = "lab")]
    #[command(flatten)]
    Lab(ptn_lab::Command),
}

fn run_actor(args: ptn_actor::Args) -> ! {
    ptn_process::init_logging();
    let result = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(anyhow::Error::from)
        .and_then(|runtime| {
            let result = runtime.block_on(async {
                tokio::select! {
                    result = ptn_actor::run(args) => result,
                    _ = ptn_process::shutdown_signal() => Ok(()),
                }
            });
            // A segment being collected on a blocking thread is dropped, not waited for.
            runtime.shutdown_timeout(std::time::Duration::from_millis(200));
            result
        });
    let code = exit_code(result);
    // That collection may still be calling libtorch: exiting normally would run libtorch's
    // static destructors under it (an internal assertion, a panic). An actor holds nothing
    // to save, so it ends without them.
    let _ = std::io::Write::flush(&mut std::io::stdout());
    // SAFETY: _exit ends the process at once; nothing after it runs.
    unsafe { libc::_exit(code) }
}

fn serve_evaluator(args: ptn_evaluator::Args) -> anyhow::Result<()> {
    ptn_process::init_logging();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(ptn_evaluator::serve(args, ptn_process::shutdown_signal()))
}

/// SIGTERM or Ctrl-C asks training to stop at the next iteration boundary, with a final
/// checkpoint (`ptn_model::stop`); a second one ends the process at once, with the status a
/// shell gives death by that signal (143 for SIGTERM, 130 for SIGINT).
pub(crate) fn stop_on_signals() {
    extern "C" fn on_signal(signal: libc::c_int) {
        if ptn_model::stop::requested() {
            // SAFETY: _exit is async-signal-safe.
            unsafe { libc::_exit(128 + signal) };
        }
        ptn_model::stop::request();
    }
    for signal in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: the handler only touches an atomic or exits.
        unsafe { libc::signal(signal, on_signal as *const () as libc::sighandler_t) };
    }
}

/// A path argument that must name an existing regular file (a FIFO or a device would hang
/// or never end the reading).
pub(crate) fn existing_file(path: &str) -> Result<PathBuf, String> {
    let path = PathBuf::from(path);
    if !path.exists() {
        return Err(format!("no such file: {}", path.display()));
    }
    ptn_process::regular_file(&path)?;
    Ok(path)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Train(args) => train::run(args),
        Command::Actor(args) => run_actor(args),
        Command::Evaluator(args) => serve_evaluator(args),
        Command::Eval(args) => eval::run(args),
        Command::Health(args) => health::run(args),
        Command::Render(args) => render::run(args),
        Command::Rollout(args) => rollout::run(args),
        Command::Trace(args) => trace::run(args),
        #[cfg(feature = "lab")]
        Command::Lab(command) => ptn_lab::run(command),
    };
    ExitCode::from(exit_code(result) as u8)
}

/// 0, or 1 after printing the error. Output cut off by its reader (`| head`) is no error.
fn exit_code(result: anyhow::Result<()>) -> i32 {
    match result {
        Ok(()) => 0,
        Err(err)
            if err
                .downcast_ref::<std::io::Error>()
                .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            0
        }
        Err(err) => {
            ptn_process::note!("ptn: error: {err:#}");
            1
        }
    }
}
