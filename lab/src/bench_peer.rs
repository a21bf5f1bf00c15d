//! The peer benchmark: Stable-Baselines3's PPO against our PPO and PTN (d = 2) on Hopper-v4,
//! same hyperparameters, same number of steps, one after another on this machine; prints
//! the machine, SPS of each and the ratios.
//!
//! Stable-Baselines3 runs in a virtual environment of its own that this command makes on
//! first use (`~/.cache/ptn/venv-peer`, from PyPI; the pins are in `bench/peer-requirements.txt`).

use ptn_process::out;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use clap::Parser;

const REQUIREMENTS: &str = include_str!("../bench/peer-requirements.txt");
const SB3_SCRIPT: &str = include_str!("../bench/sb3_ppo.py");

#[derive(Parser)]
pub struct Args {
    /// Environment steps of each run (rounded down to whole iterations of 2048).
    #[arg(long, default_value_t = 100_000)]
    steps: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Python 3 that makes the virtual environment.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Where the virtual environment lives.
    #[arg(long)]
    venv: Option<PathBuf>,
}

/// One timed run: steps done, seconds of the training loop, seconds of the whole process.
struct Timed {
    name: &'static str,
    steps: u64,
    train_seconds: f64,
    wall_seconds: f64,
}

impl Timed {
    fn sps(&self) -> f64 {
        self.steps as f64 / self.train_seconds
    }
}

pub fn run(args: Args) -> Result<()> {
    let steps = args.steps / 2048 * 2048;
    ensure!(steps > 0, "--steps must be at least 2048 (one iteration)");
    print_machine()?;
    let venv = match &args.venv {
        Some(v) => v.clone(),
        None => cache_dir()?.join("venv-peer"),
    };
    let python = peer_venv(&args.python, &venv)?;
    let scratch = tempfile::tempdir()?;

    eprintln!("Stable-Baselines3 PPO, {steps} steps ...");
    let script = scratch.path().join("sb3_ppo.py");
    fs::write(&script, SB3_SCRIPT)?;
    let start = Instant::now();
    let out = Command::new(&python)
        .arg(&script)
        .args([steps.to_string(), args.seed.to_string()])
        .output()
        .context("running Stable-Baselines3")?;
    let wall = start.elapsed().as_secs_f64();
    ensure!(
        out.status.success(),
        "Stable-Baselines3 failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let report: serde_json::Value = stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .with_context(|| format!("no JSON report from Stable-Baselines3 in:\n{stdout}"))?;
    let sb3 = Timed {
        name: "Stable-Baselines3 PPO",
        steps: report["steps"].as_u64().context("steps")?,
        train_seconds: report["learn_seconds"].as_f64().context("learn_seconds")?,
        wall_seconds: wall,
    };
    eprintln!("ours: PPO, then PTN d = 2, {steps} steps each ...");
    let ppo = ours("ptn PPO", "ppo", steps, args.seed, scratch.path())?;
    let ptn = ours("ptn PTN d = 2", "ptn", steps, args.seed, scratch.path())?;

    out!(
        "Stable-Baselines3 {} (torch {}, {} threads), Gymnasium {}; Hopper-v4, n 2048, M 64, K 10, lr 3e-4, one env",
        report["stable_baselines3"].as_str().unwrap_or("?"),
        report["torch"].as_str().unwrap_or("?"),
        report["torch_threads"],
        report["gymnasium"].as_str().unwrap_or("?"),
    )?;
    out!(
        "{:<22} {:>8} {:>11} {:>8} {:>9} {:>13}",
        "",
        "steps",
        "training s",
        "SPS",
        "wall s",
        "SPS vs SB3"
    )?;
    for t in [&sb3, &ppo, &ptn] {
        out!(
            "{:<22} {:>8} {:>11.1} {:>8.0} {:>9.1} {:>12.2}×",
            t.name,
            t.steps,
            t.train_seconds,
            t.sps(),
            t.wall_seconds,
            t.sps() / sb3.sps()
        )?;
    }
    out!(
        "training s: the training loop (SB3's model.learn, our iterations); wall s: the whole process, start-up included"
    )?;
    Ok(())
}

/// `ptn train` of this binary, single process, periodic evaluation off; the training loop's
/// seconds from the last row of progress.csv.
fn ours(name: &'static str, algo: &str, steps: u64, seed: u64, scratch: &Path) -> Result<Timed> {
    let dir = scratch.join(algo);
    let start = Instant::now();
    let out = Command::new(std::env::current_exe()?)
        .args([
            "train",
            "--env",
            "Hopper-v4",
            "--algo",
            algo,
            "--depth",
            "2",
        ])
        .args(["--steps", &steps.to_string(), "--seed", &seed.to_string()])
        .args(["--set", "eval_every=0", "--run-dir"])
        .arg(&dir)
        .output()
        .context("running ptn train")?;
    let wall = start.elapsed().as_secs_f64();
    ensure!(
        out.status.success(),
        "ptn train --algo {algo} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let progress = fs::read_to_string(dir.join("progress.csv"))?;
    let last: Vec<&str> = progress
        .lines()
        .last()
        .context("empty progress.csv")?
        .split(',')
        .collect();
    Ok(Timed {
        name,
        steps: last[1].parse()?,
        train_seconds: last[2].parse()?,
        wall_seconds: wall,
    })
}

fn cache_dir() -> Result<PathBuf> {
    let home = std::env::var_os("HOME").context("HOME is not set; give --venv")?;
    Ok(std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(home).join(".cache"))
        .join("ptn"))
}

/// The virtual environment's interpreter, making or updating it when the pins changed.
fn peer_venv(python: &str, venv: &Path) -> Result<PathBuf> {
    let interpreter = venv.join("bin/python");
    let marker = venv.join(format!(
        ".requirements-{:016x}",
        fnv1a(REQUIREMENTS.as_bytes())
    ));
    if marker.is_file() && interpreter.is_file() {
        return Ok(interpreter);
    }
    eprintln!(
        "making {} with Stable-Baselines3 from PyPI (once; torch brings its CUDA libraries, several GB) ...",
        venv.display()
    );
    let status = Command::new(python)
        .args(["-m", "venv"])
        .arg(venv)
        .status()
        .with_context(|| format!("running {python} -m venv"))?;
    ensure!(
        status.success(),
        "{python} -m venv {} failed",
        venv.display()
    );
    let requirements = venv.join("peer-requirements.txt");
    fs::write(&requirements, REQUIREMENTS)?;
    let status = Command::new(&interpreter)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "-r",
        ])
        .arg(&requirements)
        .status()
        .context("running pip")?;
    if !status.success() {
        bail!(
            "pip could not install {} (is PyPI reachable?)",
            requirements.display()
        );
    }
    fs::write(&marker, "")?;
    Ok(interpreter)
}

/// A stable hash of the pins (std's hasher may change between releases).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

fn print_machine() -> std::io::Result<()> {
    let cpuinfo = fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| {
            l.strip_prefix("model name")
                .map(|r| r.trim_start_matches([' ', '\t', ':']))
        })
        .unwrap_or("unknown CPU");
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let mem_gib = fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| {
            m.lines()
                .find_map(|l| l.strip_prefix("MemTotal:"))
                .and_then(|v| v.trim().trim_end_matches(" kB").parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0 / 1024.0);
    out!("machine: {model}, {cores} cores, {mem_gib:.0} GiB")
}
