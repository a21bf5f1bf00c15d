//! The peer benchmark: Stable-Baselines3's PPO against our PPO and PTN (d = 2) on Hopper-v4,
//! same hyperparameters, same number of steps, one after another on this machine, for each
//! seed (ours trained before the peer's run and again after it, and timed by the mean: the
//! machine's speed drifts over the peer's minutes); prints the machine, SPS of each and the
//! ratios, and how each learned: the mean return of its last 100 training episodes, and with
//! `--out` every run's episodes and the learning curves on one figure.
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
use ptn_model::Algo;
use ptn_plan::agent::mean_std;
use ptn_train::RunDir;
use ptn_train::plot::{self, Band};

use crate::reproduce::seed_band;

const REQUIREMENTS: &str = include_str!("../bench/peer-requirements.txt");
const SB3_SCRIPT: &str = include_str!("../bench/sb3_ppo.py");

/// Training episodes averaged for a run's return, as the grid's `train_return`.
const LAST_EPISODES: usize = 100;

#[derive(Parser)]
pub struct Args {
    /// Environment steps of each run (rounded down to whole iterations of 2048).
    #[arg(long, default_value_t = 100_000)]
    steps: u64,
    /// Seeds, comma-separated: each trains all three once.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    seeds: Vec<u64>,
    /// Folder for every run's training episodes (`<run>-s<seed>.csv`) and `returns.png`, the
    /// three learning curves (mean ± std over the seeds) on one figure.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Python 3 that makes the virtual environment.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Where the virtual environment lives.
    #[arg(long)]
    venv: Option<PathBuf>,
}

/// The three contenders, in the order they run and print.
const RUNS: [&str; 3] = ["Stable-Baselines3 PPO", "ptn PPO", "ptn PTN d = 2"];

/// One run: steps done, seconds of the training loop and of the whole process, and its
/// training episodes as (step, return).
#[derive(Debug)]
pub struct Run {
    pub steps: u64,
    pub train_seconds: f64,
    pub wall_seconds: f64,
    pub episodes: Vec<(f64, f64)>,
}

impl Run {
    fn sps(&self) -> f64 {
        self.steps as f64 / self.train_seconds
    }

    /// The mean return of the last [`LAST_EPISODES`] training episodes (NaN without any).
    fn final_return(&self) -> f64 {
        let last: Vec<f64> = self
            .episodes
            .iter()
            .rev()
            .take(LAST_EPISODES)
            .map(|e| e.1)
            .collect();
        if last.is_empty() {
            return f64::NAN;
        }
        last.iter().sum::<f64>() / last.len() as f64
    }
}

pub fn run(args: Args) -> Result<()> {
    let steps = args.steps / 2048 * 2048;
    ensure!(steps > 0, "--steps must be at least 2048 (one iteration)");
    ensure!(!args.seeds.is_empty(), "--seeds names no seed");
    let mut distinct = args.seeds.clone();
    distinct.sort_unstable();
    distinct.dedup();
    ensure!(
        distinct.len() == args.seeds.len(),
        "--seeds names a seed twice: {:?}",
        args.seeds
    );
    if let Some(out) = &args.out {
        fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    }
    print_machine()?;
    let venv = match &args.venv {
        Some(v) => v.clone(),
        None => cache_dir()?.join("venv-peer"),
    };
    let python = peer_venv(&args.python, &venv)?;
    let scratch = tempfile::tempdir()?;
    let ptn_command = std::env::current_exe()?;

    // runs[seed][contender]; ours_sps[seed][ours] our runs' SPS before and after the peer's.
    let mut runs: Vec<[Run; 3]> = Vec::new();
    let mut ours_sps: Vec<[(f64, f64); 2]> = Vec::new();
    let mut versions = String::new();
    let (before, after) = (scratch.path().join("before"), scratch.path().join("after"));
    for dir in [&before, &after] {
        fs::create_dir_all(dir)?;
    }
    for &seed in &args.seeds {
        // Ours first: seconds each, so a failure there shows before the peer's minutes.
        ptn_process::note!("seed {seed}: ours, PPO then PTN d = 2, {steps} steps each ...");
        let ppo = ours(&ptn_command, Algo::Ppo, steps, seed, &before)?;
        let ptn = ours(&ptn_command, Algo::Ptn, steps, seed, &before)?;
        ptn_process::note!("seed {seed}: Stable-Baselines3 PPO, {steps} steps ...");
        let (sb3, about) = stable_baselines3(&python, steps, seed, scratch.path())?;
        versions = about;
        // Ours again: the machine's speed drifts over the peer's minutes, and a run before
        // them and one after see on the mean what the peer saw, as far as the drift is even.
        ptn_process::note!("seed {seed}: ours again, after Stable-Baselines3 ...");
        let ppo_again = ours(&ptn_command, Algo::Ppo, steps, seed, &after)?;
        let ptn_again = ours(&ptn_command, Algo::Ptn, steps, seed, &after)?;
        ours_sps.push([(ppo.sps(), ppo_again.sps()), (ptn.sps(), ptn_again.sps())]);
        let seed_runs = [
            sb3,
            timed_twice(ppo, ppo_again)?,
            timed_twice(ptn, ptn_again)?,
        ];
        // Written as each seed ends, so a later seed's failure loses none of them.
        if let Some(out) = &args.out {
            write_episodes(out, seed, &seed_runs)?;
        }
        runs.push(seed_runs);
    }

    out!("{versions}; Hopper-v4, n 2048, M 64, K 10, lr 3e-4, one env")?;
    out!(
        "{:<5} {:<22} {:>8} {:>11} {:>8} {:>9} {:>11} {:>13}",
        "seed",
        "",
        "steps",
        "training s",
        "SPS",
        "wall s",
        "SPS vs SB3",
        "final return"
    )?;
    for (seed, seed_runs) in args.seeds.iter().zip(&runs) {
        for (name, r) in RUNS.iter().zip(seed_runs) {
            out!(
                "{seed:<5} {name:<22} {:>8} {:>11.1} {:>8.0} {:>9.1} {:>10.2}× {:>13.1}",
                r.steps,
                r.train_seconds,
                r.sps(),
                r.wall_seconds,
                r.sps() / seed_runs[0].sps(),
                r.final_return()
            )?;
        }
    }
    out!(
        "training s: the training loop (SB3's model.learn, our iterations); wall s: the whole process, start-up included; final return: mean of the last {LAST_EPISODES} training episodes"
    )?;
    out!("ours: the mean time of a run before Stable-Baselines3's and one after; their SPS:")?;
    for (seed, pairs) in args.seeds.iter().zip(&ours_sps) {
        for (name, (first, second)) in RUNS[1..].iter().zip(pairs) {
            out!("{seed:<5} {name:<22} before {first:.0}, after {second:.0}")?;
        }
    }
    if args.seeds.len() > 1 {
        out!("over the {} seeds, mean ± std:", args.seeds.len())?;
        for (i, name) in RUNS.iter().enumerate() {
            let (ret, ret_std) =
                mean_std(&runs.iter().map(|r| r[i].final_return()).collect::<Vec<_>>());
            let (sps, sps_std) = mean_std(&runs.iter().map(|r| r[i].sps()).collect::<Vec<_>>());
            out!("  {name:<22} final return {ret:.1} ± {ret_std:.1}, SPS {sps:.0} ± {sps_std:.0}")?;
        }
    }
    if let Some(out) = &args.out {
        draw_returns(out, args.seeds.len(), steps, &runs)?;
    }
    Ok(())
}

/// One of our runs trained twice, before and after the peer's: the mean of their times.
/// One process trains a seed the same way every time, so the two must have learnt alike.
fn timed_twice(first: Run, second: Run) -> Result<Run> {
    ensure!(
        first.steps == second.steps,
        "our run trained twice on one seed stopped at steps {} and {}: its figures would not be one run's",
        first.steps,
        second.steps
    );
    let (a, b) = (&first.episodes, &second.episodes);
    let differs = a.iter().zip(b).position(|(x, y)| x != y);
    if let Some(i) = differs.or((a.len() != b.len()).then(|| a.len().min(b.len()))) {
        let episode = |e: Option<&(f64, f64)>| {
            e.map_or("none".to_owned(), |(step, ret)| {
                format!("step {step}, return {ret:.1}")
            })
        };
        bail!(
            "our run trained twice on one seed learnt two ways: its episode {} differs ({} \
             against {}): its figures would not be one run's",
            i + 1,
            episode(a.get(i)),
            episode(b.get(i))
        );
    }
    Ok(Run {
        train_seconds: (first.train_seconds + second.train_seconds) / 2.0,
        wall_seconds: (first.wall_seconds + second.wall_seconds) / 2.0,
        ..first
    })
}

/// Each of a seed's runs' episodes as `<file name>-s<seed>.csv` in `out`.
fn write_episodes(out: &Path, seed: u64, seed_runs: &[Run; 3]) -> Result<()> {
    for (name, run) in RUNS.iter().zip(seed_runs) {
        let path = out.join(format!("{}-s{seed}.csv", file_name(name)));
        let mut csv = String::from("step,return\n");
        for (step, ret) in &run.episodes {
            csv.push_str(&format!("{step},{ret}\n"));
        }
        fs::write(&path, csv).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// `returns.png` in `out`: each contender's training return, mean ± std over the seeds.
fn draw_returns(out: &Path, seeds: usize, steps: u64, runs: &[[Run; 3]]) -> Result<()> {
    let bands: Vec<Band> = RUNS
        .iter()
        .enumerate()
        .map(|(i, name)| Band {
            label: format!("{name} ({seeds} seeds)"),
            points: seed_band(
                &runs
                    .iter()
                    .map(|r| r[i].episodes.clone())
                    .collect::<Vec<_>>(),
                steps as f64,
                50,
            ),
        })
        .collect();
    let figure = out.join("returns.png");
    plot::band_figure(
        &figure,
        "Hopper-v4: training return, Stable-Baselines3's PPO and ours",
        "episode return",
        &bands,
    )?;
    ptn_process::note!("episodes and {} in {}", figure.display(), out.display());
    Ok(())
}

/// A contender's name as a file name: `stable-baselines3-ppo`, `ptn-ppo`, `ptn-ptn-d-2`.
fn file_name(name: &str) -> String {
    name.to_lowercase()
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

/// Stable-Baselines3's PPO for `steps`; returns the run and a line naming the versions.
fn stable_baselines3(
    python: &Path,
    steps: u64,
    seed: u64,
    scratch: &Path,
) -> Result<(Run, String)> {
    let script = scratch.join("sb3_ppo.py");
    fs::write(&script, SB3_SCRIPT)?;
    let episodes_csv = scratch.join(format!("sb3-episodes-s{seed}.csv"));
    let start = Instant::now();
    let out = Command::new(python)
        .arg(&script)
        .args([steps.to_string(), seed.to_string()])
        .arg(&episodes_csv)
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
    let text = fs::read_to_string(&episodes_csv).with_context(|| {
        format!(
            "reading Stable-Baselines3's episodes, {}",
            episodes_csv.display()
        )
    })?;
    let run = Run {
        steps: report["steps"].as_u64().context("steps")?,
        train_seconds: report["learn_seconds"].as_f64().context("learn_seconds")?,
        wall_seconds: wall,
        episodes: parse_episodes(&text).with_context(|| episodes_csv.display().to_string())?,
    };
    let about = format!(
        "Stable-Baselines3 {} (torch {}, {} threads), Gymnasium {}",
        report["stable_baselines3"].as_str().unwrap_or("?"),
        report["torch"].as_str().unwrap_or("?"),
        report["torch_threads"],
        report["gymnasium"].as_str().unwrap_or("?"),
    );
    Ok((run, about))
}

/// `step,return,length` rows after a header, as (step, return).
fn parse_episodes(text: &str) -> Result<Vec<(f64, f64)>> {
    let mut lines = text.lines();
    ensure!(
        lines.next() == Some("step,return,length"),
        "the episodes file does not start with the header step,return,length"
    );
    lines
        .enumerate()
        .map(|(i, line)| {
            let fields: Vec<&str> = line.split(',').collect();
            let parsed = match fields[..] {
                [step, ret, _] => step.parse::<f64>().ok().zip(ret.parse::<f64>().ok()),
                _ => None,
            };
            match parsed {
                Some((step, ret)) if step.is_finite() && ret.is_finite() => Ok((step, ret)),
                _ => bail!("episode row {}: '{line}' is not step,return,length", i + 1),
            }
        })
        .collect()
}

/// `ptn train` of `program` (the `ptn` command), single process, periodic evaluation off,
/// PTN at d = 2; the training loop's seconds from the last row of progress.csv, the episodes
/// from episodes.csv.
pub fn ours(program: &Path, algo: Algo, steps: u64, seed: u64, scratch: &Path) -> Result<Run> {
    let dir = scratch.join(format!("{algo}-s{seed}"));
    let start = Instant::now();
    let mut command = Command::new(program);
    command.args(["train", "--env", "Hopper-v4", "--algo", &algo.to_string()]);
    if algo != Algo::Ppo {
        command.args(["--depth", "2"]);
    }
    let out = command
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
    Ok(Run {
        steps: last[1].parse()?,
        train_seconds: last[2].parse()?,
        wall_seconds: wall,
        episodes: RunDir::open(&dir)?.episode_returns()?,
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
    ptn_process::note!(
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stable_baselines3_episodes_are_read_and_bad_rows_named() {
        let text = "step,return,length\n17,12.5,17\n2048,-3.25,40\n";
        assert_eq!(
            parse_episodes(text).unwrap(),
            [(17.0, 12.5), (2048.0, -3.25)]
        );
        assert_eq!(parse_episodes("step,return,length\n").unwrap(), []);
        for (bad, needle) in [
            ("step,ret\n1,2\n", "header"),
            ("step,return,length\n1,2,3\n5,x,3\n", "row 2: '5,x,3'"),
            ("step,return,length\n1,NaN,3\n", "row 1"),
            ("step,return,length\n1,2\n", "row 1: '1,2'"),
        ] {
            let err = format!("{:#}", parse_episodes(bad).unwrap_err());
            assert!(err.contains(needle), "{needle} in {err}");
        }
    }

    #[test]
    fn a_runs_return_is_the_mean_of_its_last_100_episodes() {
        let run = |episodes: Vec<(f64, f64)>| Run {
            steps: 1,
            train_seconds: 1.0,
            wall_seconds: 1.0,
            episodes,
        };
        // 150 episodes: the first 50 (return 0) are left out.
        let episodes = (0..150)
            .map(|i| (i as f64, if i < 50 { 0.0 } else { i as f64 }))
            .collect();
        assert_eq!(
            run(episodes).final_return(),
            (50..150).sum::<i32>() as f64 / 100.0
        );
        assert!(run(vec![]).final_return().is_nan());
    }

    #[test]
    fn a_run_timed_twice_takes_the_mean_time_and_must_have_learnt_alike() {
        let run = |seconds: f64, last: f64| Run {
            steps: 2048,
            train_seconds: seconds,
            wall_seconds: seconds + 1.0,
            episodes: vec![(10.0, 1.0), (2048.0, last)],
        };
        let both = timed_twice(run(2.0, 5.0), run(4.0, 5.0)).unwrap();
        assert_eq!((both.train_seconds, both.wall_seconds), (3.0, 4.0));
        assert_eq!(both.episodes, run(0.0, 5.0).episodes);
        let err = timed_twice(run(2.0, 5.0), run(2.0, 6.0)).unwrap_err();
        assert!(
            err.to_string().contains(
                "episode 2 differs (step 2048, return 5.0 against step 2048, return 6.0)"
            ),
            "{err}"
        );
        // Any episode counts, the first too.
        let mut early = run(2.0, 5.0);
        early.episodes[0].1 = 1.5;
        let err = timed_twice(run(2.0, 5.0), early).unwrap_err().to_string();
        assert!(err.contains("episode 1 differs"), "{err}");
        let mut longer = run(2.0, 5.0);
        longer.episodes.push((2050.0, 7.0));
        let err = timed_twice(run(2.0, 5.0), longer).unwrap_err().to_string();
        assert!(
            err.contains("episode 3 differs (none against step 2050, return 7.0)"),
            "{err}"
        );
        let mut short = run(2.0, 5.0);
        short.steps = 1024;
        let err = timed_twice(run(2.0, 5.0), short).unwrap_err().to_string();
        assert!(err.contains("stopped at steps 2048 and 1024"), "{err}");
    }

    #[test]
    fn contenders_get_distinct_file_names() {
        let names = RUNS.map(file_name);
        assert_eq!(names, ["stable-baselines3-ppo", "ptn-ppo", "ptn-ptn-d-2"]);
    }
}
