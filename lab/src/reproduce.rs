//! `ptn reproduce`: the paper's comparison grid (algorithms × tasks × seeds at a step budget)
//! trained with the distributed trainer, then evaluated and summarised beside the paper.
//!
//! Each run is its own `ptn train --actors N` process writing `<out>/runs/<task>-<algo>-s<seed>`;
//! a finished run leaves `final.json` there and is skipped next time, an interrupted one is
//! resumed from its latest checkpoint, so a crash loses at most the iterations since then.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, bail, ensure};
use clap::Parser;
use ptn_model::config::override_key;
use ptn_model::{Algo, Config};
use ptn_plan::agent::{Agent, TestPolicy, mean_std};
use ptn_plan::planner::TreeParams;
use ptn_tasks::TaskId;
use ptn_train::RunDir;
use ptn_train::plot::{self, Band, Bar};
use serde::{Deserialize, Serialize};

use crate::{claims, paper};

#[derive(Parser)]
pub struct Args {
    /// Tasks, comma-separated Gymnasium names.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "Hopper-v4,InvertedDoublePendulum-v4,HalfCheetah-v4"
    )]
    tasks: Vec<String>,
    /// Algorithms, comma-separated: ppo, ppn, ptn.
    #[arg(long, value_delimiter = ',', default_value = "ppo,ppn,ptn")]
    algos: Vec<String>,
    /// Seeds, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    seeds: Vec<u64>,
    /// Environment steps of every run.
    #[arg(long, default_value_t = 1_000_000)]
    steps: u64,
    /// Results folder: runs/, logs/, results.csv, report.md and the figures. The report
    /// covers every finished run of the folder at `--steps`, not only this call's grid.
    #[arg(long, default_value = "results/reproduce")]
    out: PathBuf,
    /// Runs trained at the same time; each run's update then takes one thread when there
    /// are fewer than 2 cores a run, else the faster of 1 and 2 (`update_threads = 0`),
    /// unless `--set update_threads=N` says otherwise.
    #[arg(long, default_value_t = 1, conflicts_with = "report_only")]
    jobs: usize,
    /// Local actor processes of each run's learner (they meet it in shared memory, which
    /// takes 64 at most).
    #[arg(long, default_value_t = 1, conflicts_with = "report_only",
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=ptn_transport::shm::MAX_ACTORS as u64))]
    actors: usize,
    /// Episodes of each final evaluation (model-free mean action; π-Q tree for PTN).
    #[arg(long, default_value_t = 10, conflicts_with = "report_only")]
    eval_episodes: usize,
    /// A setting for every run, `key=value` (repeatable), as for `ptn train --set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Only rebuild results.csv, report.md, the figures and the zoo from the finished runs.
    #[arg(long)]
    report_only: bool,
    /// The folder holding `ptn experiment`'s `table1/<task>/` and `table2/<task>/`, whose
    /// numbers the report's verdicts on the paper's claims read [default: results, where
    /// a claim without its table is "not measured"].
    #[arg(long)]
    tables: Option<PathBuf>,
    /// Another results folder of `ptn reproduce` (the same step budget, another setting): the
    /// report adds each cell both hold, this folder's returns beside the baseline's with the
    /// difference and its verdict, and both folders' training curves per task.
    #[arg(long)]
    baseline: Option<PathBuf>,
}

/// Another results folder's finished runs, for `--baseline`.
struct Baseline {
    dir: PathBuf,
    outcomes: Vec<(RunSpec, Outcome)>,
}

/// One cell of the grid for one seed.
#[derive(Clone, Debug)]
struct RunSpec {
    task: TaskId,
    algo: Algo,
    seed: u64,
}

impl RunSpec {
    fn name(&self) -> String {
        format!("{}-{}-s{}", self.task, self.algo, self.seed)
    }

    /// The run's final policy in the results folder's zoo.
    fn zoo_file(&self) -> String {
        format!("{}.safetensors", self.name())
    }
}

/// What a finished run leaves in `final.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Outcome {
    task: String,
    algo: String,
    seed: u64,
    steps: u64,
    /// Wall time of the training loop over all sessions of the run, seconds: the run's own
    /// `progress.csv` says it (read again for every report, so older outcomes agree too).
    train_seconds: f64,
    /// Mean return of the last 100 training episodes (the behaviour policy, as Figure 5 plots).
    train_return: f64,
    /// The model-free policy's mean action, `eval_episodes` episodes.
    model_free_return: f64,
    model_free_std: f64,
    /// PTN only: π-Q-backup tree policy, d = 2, b = 5, λ = 0.95.
    tree_return: Option<f64>,
    tree_std: Option<f64>,
    eval_episodes: usize,
}

pub fn run(args: Args) -> Result<()> {
    let specs = grid(&args)?;
    let tables = match &args.tables {
        Some(dir) => {
            ensure!(
                dir.is_dir(),
                "--tables {}: {} (it holds `ptn experiment`'s table1/ and table2/)",
                dir.display(),
                if dir.exists() {
                    "not a folder"
                } else {
                    "no such folder"
                }
            );
            dir.clone()
        }
        None => PathBuf::from("results"),
    };
    ensure!(
        !args.report_only || args.overrides.is_empty(),
        "--set shapes the runs it trains, and --report-only trains none: the report reads each \
         finished run's own config.toml"
    );
    // Each run's configuration, checked before any folder is touched.
    let asked = match args.report_only {
        true => Vec::new(),
        false => check_settings(&args, &specs)?,
    };
    if let Some(base) = &args.baseline {
        ensure!(
            base.join("runs").is_dir(),
            "--baseline {}: no runs/ folder there, so not a results folder of `ptn reproduce`",
            base.display()
        );
        ensure!(
            fs::canonicalize(base).ok() != fs::canonicalize(&args.out).ok(),
            "--baseline {} is the --out folder itself",
            base.display()
        );
    }
    ensure!(args.jobs >= 1, "--jobs must be at least 1");
    ensure!(
        args.eval_episodes >= 1,
        "--eval-episodes must be at least 1"
    );
    let runs = args.out.join("runs");
    let logs = args.out.join("logs");
    if args.report_only {
        // A report of nothing makes no folders.
        ensure!(
            runs.is_dir(),
            "no run of {} steps has finished in {}: it has no runs folder",
            args.steps,
            args.out.display()
        );
    } else {
        for dir in [&runs, &logs] {
            fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
    }
    let mut failures = Vec::new();
    if !args.report_only {
        let mut pending = VecDeque::new();
        for (spec, asked) in specs.iter().zip(&asked) {
            let dir = runs.join(spec.name());
            let done = read_outcome(&dir)?;
            if let Some(done) = &done {
                ensure!(
                    done.steps == args.steps,
                    "{} was trained for {} steps, not {}; use another --out",
                    spec.name(),
                    done.steps,
                    args.steps
                );
                // Kept, its final returns would stand beside others of another sample size.
                ensure!(
                    done.eval_episodes == args.eval_episodes,
                    "{} was evaluated on {} episodes, not {}; give --eval-episodes {} or use \
                     another --out",
                    spec.name(),
                    done.eval_episodes,
                    args.eval_episodes,
                    done.eval_episodes
                );
            }
            same_settings(spec, asked, &dir)?;
            match done {
                Some(_) => ptn_process::note!("{}: finished earlier, kept", spec.name()),
                None => pending.push_back(spec.clone()),
            }
        }
        ptn_process::note!(
            "reproduce: {} runs, {} to train, {} at a time → {}",
            specs.len(),
            pending.len(),
            args.jobs,
            args.out.display()
        );
        let total = pending.len();
        let queue = Mutex::new(pending);
        let failed = Mutex::new(Vec::new());
        let started = Mutex::new(0usize);
        std::thread::scope(|scope| {
            for _ in 0..args.jobs.min(total.max(1)) {
                scope.spawn(|| {
                    loop {
                        let Some(spec) = queue.lock().expect("queue").pop_front() else {
                            break;
                        };
                        let k = {
                            let mut n = started.lock().expect("counter");
                            *n += 1;
                            *n
                        };
                        ptn_process::note!("[{k}/{total}] {}: training", spec.name());
                        match train_and_evaluate(&args, &spec, &runs, &logs) {
                            Ok(o) => ptn_process::note!(
                                "[{k}/{total}] {}: done in {:.0} s; training return {:.1}, \
                                 model-free {:.1}{}",
                                spec.name(),
                                o.train_seconds,
                                o.train_return,
                                o.model_free_return,
                                o.tree_return
                                    .map_or(String::new(), |t| format!(", π-Q d2 b5 {t:.1}"))
                            ),
                            Err(err) => {
                                ptn_process::note!(
                                    "[{k}/{total}] {}: FAILED: {err:#}",
                                    spec.name()
                                );
                                failed.lock().expect("failures").push(spec.name());
                            }
                        }
                    }
                });
            }
        });
        failures = failed.into_inner().expect("failures");
    }
    let zoo = args.out.join(ZOO);
    let mut outcomes = Vec::new();
    for spec in &specs {
        // A run resumed with its own budget, or any run under --report-only, may be of
        // another budget than this call's.
        let dir = runs.join(spec.name());
        if let Some(o) = read_outcome(&dir)?
            && in_its_own_folder(&spec.name(), &o.spec(&dir)?)
            && of_budget(&spec.name(), &o, args.steps)
        {
            outcomes.push((spec.clone(), o));
        }
    }
    let of_this_call = outcomes.len();
    // The folder's other finished runs stay in its report and zoo manifest: a call for one
    // task or algorithm must not drop the rest of the grid's rows.
    outcomes.extend(finished_elsewhere(&runs, &specs, args.steps)?);
    if !outcomes.is_empty() {
        fs::create_dir_all(&zoo).with_context(|| format!("creating {}", zoo.display()))?;
    }
    for (spec, o) in &mut outcomes {
        let dir = runs.join(spec.name());
        o.train_seconds = RunDir::open(&dir)?.training_seconds()?;
        let entry = zoo.join(spec.zoo_file());
        if export_policy(&dir, &entry)? {
            ptn_process::note!("{}: final policy → {}", spec.name(), entry.display());
        }
    }
    let baseline = match &args.baseline {
        Some(dir) => {
            let outcomes = finished_elsewhere(&dir.join("runs"), &[], args.steps)?;
            ensure!(
                !outcomes.is_empty(),
                "--baseline {}: no run of {} steps has finished there",
                dir.display(),
                args.steps
            );
            Some(Baseline {
                dir: dir.clone(),
                outcomes,
            })
        }
        None => None,
    };
    if outcomes.is_empty() {
        // A call with the wrong --steps must not empty the folder's report.
        ensure!(
            !failures.is_empty(),
            "no run of {} steps has finished in {}; its report is left as it was",
            args.steps,
            args.out.display()
        );
    } else {
        write_results(&args.out, &tables, &outcomes, baseline.as_ref())?;
    }
    let others = outcomes.len() - of_this_call;
    ptn_process::note!(
        "reproduce: {of_this_call} of {} runs finished{}; report {}",
        specs.len(),
        if others > 0 {
            format!(", reported with {others} more finished runs of this folder")
        } else {
            String::new()
        },
        args.out.join("report.md").display()
    );
    if !failures.is_empty() {
        bail!(
            "{} runs failed (logs in {}): {}",
            failures.len(),
            logs.display(),
            failures.join(", ")
        );
    }
    Ok(())
}

fn grid(args: &Args) -> Result<Vec<RunSpec>> {
    let tasks = args
        .tasks
        .iter()
        .map(|t| TaskId::parse(t).map_err(anyhow::Error::from))
        .collect::<Result<Vec<_>>>()?;
    let algos = args
        .algos
        .iter()
        .map(|a| {
            a.parse::<Algo>()
                .map_err(|e| anyhow::anyhow!("--algos: {e}"))
        })
        .collect::<Result<Vec<_>>>()?;
    ensure!(
        !tasks.is_empty() && !algos.is_empty() && !args.seeds.is_empty(),
        "the grid is empty: give --tasks, --algos and --seeds"
    );
    ensure!(args.steps > 0, "--steps must be positive");
    repeated("--tasks", &tasks)?;
    repeated("--algos", &algos)?;
    repeated("--seeds", &args.seeds)?;
    let mut specs = Vec::new();
    for &task in &tasks {
        for &algo in &algos {
            for &seed in &args.seeds {
                specs.push(RunSpec { task, algo, seed });
            }
        }
    }
    Ok(specs)
}

/// Refuses a list that names an item twice: its runs would be queued, and trained, twice.
fn repeated<T: PartialEq + std::fmt::Display>(flag: &str, items: &[T]) -> Result<()> {
    for (i, item) in items.iter().enumerate() {
        ensure!(!items[..i].contains(item), "{flag} names {item} twice");
    }
    Ok(())
}

/// The finished runs in `runs` that `specs` does not name, in folder-name order; a run of
/// another step budget (its returns are not comparable) or in a folder not named after the
/// run its `final.json` describes is left out, and said so.
fn finished_elsewhere(
    runs: &Path,
    specs: &[RunSpec],
    steps: u64,
) -> Result<Vec<(RunSpec, Outcome)>> {
    let named: Vec<String> = specs.iter().map(RunSpec::name).collect();
    let mut dirs: Vec<PathBuf> = fs::read_dir(runs)
        .with_context(|| format!("listing {}", runs.display()))?
        .map(|entry| entry.map(|e| e.path()))
        .collect::<std::io::Result<_>>()
        .with_context(|| format!("listing {}", runs.display()))?;
    dirs.sort();
    let mut found = Vec::new();
    for dir in dirs {
        let name = dir
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        if named.contains(&name) {
            continue;
        }
        let Some(outcome) = read_outcome(&dir)? else {
            continue;
        };
        let spec = outcome.spec(&dir)?;
        if in_its_own_folder(&name, &spec) && of_budget(&name, &outcome, steps) {
            found.push((spec, outcome));
        }
    }
    Ok(found)
}

/// Whether the outcome of `spec` lies in the folder named for it; says so when not (a
/// final.json copied or edited into another run's folder).
fn in_its_own_folder(name: &str, spec: &RunSpec) -> bool {
    if spec.name() != name {
        ptn_process::note!(
            "{name}: its final.json is the outcome of {}; left out of this report",
            spec.name()
        );
    }
    spec.name() == name
}

/// Whether the run `name` was trained for `steps`; says so when not, as one report must
/// not set runs of different budgets side by side.
fn of_budget(name: &str, outcome: &Outcome, steps: u64) -> bool {
    if outcome.steps != steps {
        ptn_process::note!(
            "{name}: trained for {} steps, not {steps}; left out of this report",
            outcome.steps
        );
    }
    outcome.steps == steps
}

fn read_outcome(run: &Path) -> Result<Option<Outcome>> {
    let path = run.join("final.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text = fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let not_an_outcome = || {
        format!(
            "{} is not a run outcome; delete it to redo the run",
            path.display()
        )
    };
    let outcome: Outcome = serde_json::from_str(&text).with_context(not_an_outcome)?;
    let spreads = [Some(outcome.model_free_std), outcome.tree_std];
    if outcome.eval_episodes == 0 || spreads.into_iter().flatten().any(|s| s < 0.0) {
        bail!(
            "{}: eval_episodes {} and standard deviations {spreads:?} (at least one episode; \
             no spread below 0)",
            not_an_outcome(),
            outcome.eval_episodes
        );
    }
    Ok(Some(outcome))
}

impl Outcome {
    /// The run this outcome says it is of.
    fn spec(&self, dir: &Path) -> Result<RunSpec> {
        Ok(RunSpec {
            task: TaskId::parse(&self.task)
                .with_context(|| format!("{}/final.json", dir.display()))?,
            algo: self
                .algo
                .parse()
                .map_err(|e| anyhow::anyhow!("{}/final.json: {e}", dir.display()))?,
            seed: self.seed,
        })
    }
}

/// Whether `run`'s `checkpoints/` holds a checkpoint file.
fn holds_checkpoints(run: &Path) -> bool {
    fs::read_dir(run.join("checkpoints")).is_ok_and(|entries| {
        entries.filter_map(|e| e.ok()).any(|e| {
            e.file_name()
                .to_str()
                .is_some_and(|n| n.starts_with("checkpoint-") && n.ends_with(".safetensors"))
        })
    })
}

/// The settings the grid's flags give each run, with the flag that gives each.
const GRID_SETTINGS: [(&str, &str); 4] = [
    ("env", "--tasks"),
    ("algo", "--algos"),
    ("seed", "--seeds"),
    ("total_steps", "--steps"),
];

/// Settings that change how fast a run trains or how often it reports, not what it learns:
/// a run is kept or resumed whatever this call gives them (`--jobs` sets `update_threads`).
pub(crate) const HOW_IT_RUNS: [&str; 5] = [
    "update_threads",
    "torch_threads",
    "checkpoint_every",
    "eval_every",
    "eval_episodes",
];

/// One run's settings as `ptn train --set` items: its cell of the grid, the protocol, then
/// the user's `--set`s.
fn run_settings(args: &Args, spec: &RunSpec) -> Vec<String> {
    // Runs side by side share the cores: a run with 2 cores of its own times 1 thread
    // against 2 as `update_threads = 0` does, one with fewer takes 1, unless the user's
    // `--set`, later, says.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = if cores / args.jobs.max(1) >= 2 { 0 } else { 1 };
    let mut settings = vec![
        format!("env=\"{}\"", spec.task),
        format!("algo=\"{}\"", spec.algo),
        format!("seed={}", spec.seed),
        format!("total_steps={}", args.steps),
        // Training is timed and compared on the behaviour policy; the final evaluation
        // measures the test policies.
        "eval_every=0".to_owned(),
        format!("update_threads={threads}"),
    ];
    // The user's --set replaces a default of the grid's (a setting is taken once).
    let given: Vec<&str> = args
        .overrides
        .iter()
        .map(|item| override_key(item))
        .collect();
    settings.retain(|item| !given.contains(&override_key(item)));
    // PPO has no training depth: a grid's depth is its PPN and PTN runs'.
    let ppo_depth = |item: &&String| spec.algo == Algo::Ppo && override_key(item) == "depth";
    settings.extend(
        args.overrides
            .iter()
            .filter(|item| !ppo_depth(item))
            .cloned(),
    );
    settings
}

/// Each run's configuration, refusing `--set`s this call cannot honour: one that sets what a
/// grid flag gives, or settings that do not make a valid run.
fn check_settings(args: &Args, specs: &[RunSpec]) -> Result<Vec<Config>> {
    for item in &args.overrides {
        let key = override_key(item);
        if let Some((_, flag)) = GRID_SETTINGS.iter().find(|(k, _)| *k == key) {
            bail!("--set {item}: the grid gives every run its {key}; use {flag}");
        }
    }
    specs
        .iter()
        .map(|spec| {
            let cfg = Config::load(None, &run_settings(args, spec))
                .with_context(|| format!("the settings of {}", spec.name()))?;
            ensure!(
                cfg.num_envs % args.actors == 0,
                "num_envs ({}) must be a multiple of --actors ({}): each actor steps as many \
                 environments",
                cfg.num_envs,
                args.actors
            );
            Ok(cfg)
        })
        .collect()
}

/// Refuses to keep or resume the run in `dir` if it was started with other settings than
/// `asked`, this call's: its numbers would stand in the report for settings they were not
/// trained with. A folder without a checkpoint or an outcome is trained afresh, so anything
/// goes.
fn same_settings(spec: &RunSpec, asked: &Config, dir: &Path) -> Result<()> {
    let saved = dir.join("config.toml");
    if !saved.is_file() || !(dir.join("final.json").is_file() || holds_checkpoints(dir)) {
        return Ok(());
    }
    let started = RunDir::open(dir)
        .and_then(|run| run.resumed_config(&[]))
        .with_context(|| format!("the run {}", spec.name()))?;
    let differs = started
        .differences(asked)
        .into_iter()
        .filter(|(key, ..)| !HOW_IT_RUNS.contains(&key.as_str()))
        // PPO has no training depth.
        .find(|(key, ..)| !(key == "depth" && spec.algo == Algo::Ppo));
    if let Some((key, theirs, ours)) = differs {
        let own = match GRID_SETTINGS.iter().find(|(k, _)| *k == key) {
            Some((_, flag)) => format!("{flag} {}", theirs.trim_matches('"')),
            None => format!("--set {key}={theirs}"),
        };
        bail!(
            "{} was started with {key} = {theirs}, where this call gives {key} = {ours}; use \
             another --out, or the run's own setting ({own})",
            spec.name()
        );
    }
    Ok(())
}

/// Trains one run to its end (resuming it if an earlier attempt left a checkpoint), then
/// evaluates it and writes `final.json`.
fn train_and_evaluate(args: &Args, spec: &RunSpec, runs: &Path, logs: &Path) -> Result<Outcome> {
    let dir = runs.join(spec.name());
    let latest = RunDir::open(&dir).and_then(|r| r.latest_checkpoint());
    let resumable = dir.join("config.toml").is_file() && latest.is_ok();
    if !resumable && dir.exists() {
        if let (Err(err), true) = (&latest, holds_checkpoints(&dir)) {
            // Checkpoints that the pointer lost are still hours of training: say so rather
            // than clear them.
            bail!(
                "{} holds checkpoints but cannot be resumed: {err:#}; point checkpoints/latest \
                 at one of them, or delete the folder to train the run again",
                dir.display()
            );
        }
        // Stopped before its first checkpoint: nothing worth keeping.
        fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    let mut command = Command::new(std::env::current_exe()?);
    command.args(["train", "--actors", &args.actors.to_string()]);
    if resumable {
        command.arg("--resume").arg(&dir);
    } else {
        command.arg("--run-dir").arg(&dir);
        for setting in run_settings(args, spec) {
            command.args(["--set", &setting]);
        }
    }
    record_commit(&dir)?;
    let log_path = logs.join(format!("{}.log", spec.name()));
    let log = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    command
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    ptn_process::die_with_parent(&mut command);
    let status = command.status().context("starting `ptn train`")?;
    ensure!(
        status.success(),
        "`ptn train` ended with {status}; see {}",
        log_path.display()
    );
    let outcome = evaluate(spec, &dir, args.eval_episodes)?;
    let tmp = dir.join("final.json.tmp");
    fs::write(&tmp, serde_json::to_string_pretty(&outcome)?)?;
    fs::rename(&tmp, dir.join("final.json"))?;
    Ok(outcome)
}

/// The file of a run folder listing the commits of the binaries that trained it, one a line,
/// in the order they took it up (a run resumed by a newer build lists both).
const COMMITS: &str = "commits";

/// Notes the commit this binary was built from as one that trains the run in `dir`.
fn record_commit(dir: &Path) -> Result<()> {
    let commit = env!("PTN_COMMIT");
    let path = dir.join(COMMITS);
    let known = fs::read_to_string(&path).unwrap_or_default();
    if known.lines().last() != Some(commit) {
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        fs::write(&path, format!("{known}{commit}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Writes the final policy of the finished run in `run` to the zoo as `entry` (network,
/// normalisers and configuration, no optimiser state), unless the entry already holds it;
/// says whether it wrote one. A run whose checkpoints are gone (a committed grid keeps only
/// the zoo) leaves its entry as it is; a run trained again replaces an entry of the old one,
/// so the zoo never disagrees with the manifest written beside it.
fn export_policy(run: &Path, entry: &Path) -> Result<bool> {
    let Ok(checkpoint) = RunDir::open(run).and_then(|r| r.latest_checkpoint()) else {
        return Ok(false);
    };
    let policy = ptn_model::checkpoint::read(&checkpoint)?.policy_only()?;
    let bytes = ptn_model::checkpoint::to_bytes(&policy)?;
    // Compared as read back: the file's bytes order the metadata as a hash map does.
    let fresh = ptn_model::checkpoint::from_bytes(&bytes, "the exported policy")?;
    if ptn_model::checkpoint::read(entry).is_ok_and(|held| held == fresh) {
        return Ok(false);
    }
    ptn_model::checkpoint::write_bytes_atomic(entry, &bytes)?;
    Ok(true)
}

fn evaluate(spec: &RunSpec, dir: &Path, episodes: usize) -> Result<Outcome> {
    let run = RunDir::open(dir)?;
    let train_seconds = run.training_seconds()?;
    let returns = run.episode_returns()?;
    ensure!(!returns.is_empty(), "{} logged no episodes", dir.display());
    let last: Vec<f64> = returns.iter().rev().take(100).map(|(_, r)| *r).collect();
    let agent = Agent::load(dir)?;
    // Evaluation episodes get seeds of their own, apart from every training seed.
    let seed = 1_000_000 + spec.seed;
    let never = AtomicBool::new(false);
    let returns_of = |policy: &TestPolicy| -> Result<(f64, f64)> {
        let episodes = agent.evaluate(episodes, seed, policy, &never, |_, _| {})?;
        Ok(mean_std(
            &episodes.iter().map(|e| e.total_reward).collect::<Vec<_>>(),
        ))
    };
    let (model_free_return, model_free_std) = returns_of(&TestPolicy::Mean)?;
    let tree = if spec.algo == Algo::Ptn {
        Some(returns_of(&TestPolicy::Tree(TreeParams::paper(
            agent.cfg.gamma,
        )))?)
    } else {
        None
    };
    Ok(Outcome {
        task: spec.task.to_string(),
        algo: spec.algo.to_string(),
        seed: spec.seed,
        steps: agent.cfg.total_steps,
        train_seconds,
        train_return: last.iter().sum::<f64>() / last.len() as f64,
        model_free_return,
        model_free_std,
        tree_return: tree.map(|t| t.0),
        tree_std: tree.map(|t| t.1),
        eval_episodes: episodes,
    })
}

/// Points of a Figure 5 curve: the mean training return of each seed in equal step bins
/// (a bin with no finished episode repeats the last value), then mean ± std over seeds.
pub(crate) fn seed_band(
    per_seed: &[Vec<(f64, f64)>],
    steps: f64,
    bins: usize,
) -> Vec<(f64, f64, f64)> {
    let width = steps / bins as f64;
    let binned: Vec<Vec<Option<f64>>> = per_seed
        .iter()
        .map(|episodes| {
            let mut sums = vec![(0.0, 0usize); bins];
            for &(step, ret) in episodes {
                let b = ((step / width).ceil() as usize).clamp(1, bins) - 1;
                sums[b].0 += ret;
                sums[b].1 += 1;
            }
            let mut last = None;
            sums.iter()
                .map(|&(sum, n)| {
                    if n > 0 {
                        last = Some(sum / n as f64);
                    }
                    last
                })
                .collect()
        })
        .collect();
    (0..bins)
        .filter_map(|b| {
            let values: Vec<f64> = binned.iter().filter_map(|s| s[b]).collect();
            // A point only once every seed has one, so the band is over all seeds.
            (values.len() == per_seed.len()).then(|| {
                let (m, s) = mean_std(&values);
                ((b + 1) as f64 * width, m, s)
            })
        })
        .collect()
}

fn cell(outcomes: &[(RunSpec, Outcome)], task: TaskId, algo: Algo) -> Vec<&Outcome> {
    outcomes
        .iter()
        .filter(|(s, _)| s.task == task && s.algo == algo)
        .map(|(_, o)| o)
        .collect()
}

fn pm((mean, std): (f64, f64)) -> String {
    format!("{mean:.1} ± {std:.1}")
}

/// Mean ± std over seeds; one seed's value alone, as it has no spread to show; "–" for none.
pub(crate) fn over_seeds(xs: &[f64]) -> String {
    match xs {
        [] => "–".into(),
        [one] => format!("{one:.1} (one seed)"),
        _ => pm(mean_std(xs)),
    }
}

/// Each run's saved configuration, in the order of `outcomes`.
fn run_configs(out: &Path, outcomes: &[(RunSpec, Outcome)]) -> Result<Vec<ptn_model::Config>> {
    outcomes
        .iter()
        .map(|(spec, _)| {
            let config = out.join("runs").join(spec.name()).join("config.toml");
            ptn_model::Config::load_saved(&config, &[])
                .with_context(|| format!("{}", config.display()))
        })
        .collect()
}

/// All tasks' Figure 5 panels in one figure.
const FIGURE5_ALL: &str = "figure5-all-tasks.png";

/// results.csv, report.md, figure5-<task>.png, figure5-all-tasks.png and final-returns.png.
fn write_results(
    out: &Path,
    tables: &Path,
    outcomes: &[(RunSpec, Outcome)],
    baseline: Option<&Baseline>,
) -> Result<()> {
    let configs = run_configs(out, outcomes)?;
    fs::write(out.join("results.csv"), results_csv(outcomes, &configs)?)?;
    write_zoo_manifest(out, outcomes)?;
    let depths = crate::distinct(
        configs
            .iter()
            .filter(|c| c.algo != Algo::Ppo)
            .map(|c| c.depth),
    );
    // Table 3 compares a task's PTN and PPN runs across depths, so their inits are the ones
    // that must agree.
    let grid_inits = |task: TaskId| {
        crate::distinct(
            outcomes
                .iter()
                .zip(&configs)
                .filter(|((spec, _), _)| spec.task == task && spec.algo != Algo::Ppo)
                .map(|(_, c)| c.weight_init.to_string()),
        )
    };
    let listed: Vec<String> = depths.iter().map(usize::to_string).collect();
    let listed = if listed.is_empty() {
        claims::GRID_DEPTH.to_string()
    } else {
        listed.join(", ")
    };
    let mut tasks: Vec<TaskId> = outcomes.iter().map(|(s, _)| s.task).collect();
    tasks.sort_by_key(|t| t.to_string());
    tasks.dedup();
    let mut md = String::from(
        "# Reproduction grid\n\n\
         Mean ± std over seeds (each seed's value is one run's mean). *Training* is the mean \
         return of the last 100 training episodes (the behaviour policy, as Figure 5 plots); \
         *model-free* evaluates the mean action and *π-Q d2 b5* the paper's tree policy \
         (π-Q-backup, d = 2, b = 5, λ = 0.95) on fresh episodes. Paper columns: Table 2 \
         (PTN π-Q, b = 5) and Table 3 (model-free PTN and PPN at two training depths; the paper \
         ran the -v2 tasks).\n\n\
         | task | algo | seeds | steps | training | model-free | π-Q d2 b5 | paper π-Q b5 | paper model-free (Table 3) |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let mut bar_groups = Vec::new();
    let mut panels = Vec::new();
    for &task in &tasks {
        let mut bars = Vec::new();
        for algo in [Algo::Ppo, Algo::Ppn, Algo::Ptn] {
            let runs = cell(outcomes, task, algo);
            if !runs.is_empty() {
                bars.extend(summary_row(&mut md, task, algo, &runs)?);
            }
        }
        bar_groups.push((task.to_string(), bars));
        let bands = figure5_bands(out, task, outcomes)?;
        plot::band_figure(
            &out.join(format!("figure5-{task}.png")),
            &format!("{task}: training return, mean ± std over seeds"),
            "episode return",
            &bands,
        )?;
        panels.push((task.to_string(), bands));
    }
    if !panels.is_empty() {
        plot::band_panels(
            &out.join(FIGURE5_ALL),
            &format!(
                "Figure 5: training return of PPO, PPN and PTN (d = {listed}), mean ± std over seeds"
            ),
            "episode return",
            &panels,
        )?;
    }
    md.push_str(&mixed_inits(&configs));
    md.push_str("\n## The paper's claims, checked\n\n");
    if depths.iter().all(|&d| d == claims::GRID_DEPTH) {
        md.push_str(&claims::report(tables, &tasks, grid_inits, |task, algo| {
            cell(outcomes, task, algo)
                .iter()
                .map(|o| claims::SeedReturns {
                    train: o.train_return,
                    model_free: o.model_free_return,
                    tree: o.tree_return,
                })
                .collect()
        }));
    } else {
        // The verdicts read the runs as the d = 2 grid; a Table 3 folder is read by that
        // grid's report instead.
        writeln!(
            md,
            "These PTN and PPN runs train at depth {listed}, not the grid's d = {}: the verdicts \
             are the d = {} grid's report's, which reads this folder's results.csv for Table 3 \
             when it lies in `table3/depth<d>/` of its `--tables`.",
            claims::GRID_DEPTH,
            claims::GRID_DEPTH
        )?;
    }
    let baseline_figures = match baseline {
        Some(base) => baseline_section(&mut md, out, &tasks, outcomes, base)?,
        None => Vec::new(),
    };
    md.push_str(&zoo_section(out, outcomes.iter().map(|(spec, _)| spec)));
    md.push_str("\n## Figures\n\n");
    writeln!(md, "![every task]({FIGURE5_ALL})\n")?;
    for task in &tasks {
        writeln!(md, "![{task}](figure5-{task}.png)")?;
    }
    for file in &baseline_figures {
        writeln!(md, "![against the baseline]({file})")?;
    }
    md.push_str("\n![final returns](final-returns.png)\n");
    fs::write(out.join("report.md"), md)?;
    if !bar_groups.is_empty() {
        plot::bar_panels(
            &out.join("final-returns.png"),
            "Final returns (mean ± std over seeds)",
            &bar_groups,
        )?;
    }
    Ok(())
}

/// `--baseline`'s section of the report: each cell both folders hold, this folder's returns
/// beside the baseline's with the difference and its verdict. Returns the figures it drew, one
/// per task, with both folders' training curves.
fn baseline_section(
    md: &mut String,
    out: &Path,
    tasks: &[TaskId],
    outcomes: &[(RunSpec, Outcome)],
    base: &Baseline,
) -> Result<Vec<String>> {
    writeln!(
        md,
        "\n## Against the baseline\n\n\
         This folder's runs beside those of `{}` (the same step budget), cell by cell: mean ± \
         std over each folder's seeds, and the difference (this folder less the baseline) with \
         its standard error, the two folders' errors combined; *higher* or *lower* only beyond \
         twice that error.\n\n\
         | task | algo | seeds (here / baseline) | training | baseline | difference | verdict | \
         model-free | baseline | difference | verdict |\n\
         |---|---|---|---:|---:|---:|---|---:|---:|---:|---|",
        base.dir.display()
    )?;
    let returns: [fn(&Outcome) -> f64; 2] = [|o| o.train_return, |o| o.model_free_return];
    let mut figures = Vec::new();
    for &task in tasks {
        let mut compared = false;
        for algo in [Algo::Ppo, Algo::Ppn, Algo::Ptn] {
            let (ours, theirs) = (cell(outcomes, task, algo), cell(&base.outcomes, task, algo));
            if ours.is_empty() || theirs.is_empty() {
                continue;
            }
            compared = true;
            write!(
                md,
                "| {task} | {algo} | {} / {} |",
                ours.len(),
                theirs.len()
            )?;
            for of in returns {
                let here: Vec<f64> = ours.iter().map(|o| of(o)).collect();
                let there: Vec<f64> = theirs.iter().map(|o| of(o)).collect();
                let (shift, gap) = claims::against_baseline(&here, &there);
                write!(
                    md,
                    " {} | {} | {gap} | {shift} |",
                    over_seeds(&here),
                    over_seeds(&there)
                )?;
            }
            md.push('\n');
        }
        if !compared {
            continue;
        }
        let mut bands = figure5_bands(out, task, outcomes)?;
        for mut band in figure5_bands(&base.dir, task, &base.outcomes)? {
            band.label = format!("{}, baseline", band.label);
            bands.push(band);
        }
        let file = format!("against-baseline-{task}.png");
        plot::band_figure(
            &out.join(&file),
            &format!("{task}: training return here and in the baseline, mean ± std over seeds"),
            "episode return",
            &bands,
        )?;
        figures.push(file);
    }
    if figures.is_empty() {
        md.push_str("\nNo cell of this folder has runs in the baseline.\n");
    }
    Ok(figures)
}

/// The folder of a results folder that holds the finished runs' final policies.
const ZOO: &str = "zoo";

/// `zoo/manifest.json`: what each policy in the zoo is, how it scored and which commits
/// trained it.
fn write_zoo_manifest(out: &Path, outcomes: &[(RunSpec, Outcome)]) -> Result<()> {
    let mut entries = Vec::new();
    for (spec, o) in outcomes {
        let file = spec.zoo_file();
        if !out.join(ZOO).join(&file).is_file() {
            continue;
        }
        let commits = fs::read_to_string(out.join("runs").join(spec.name()).join(COMMITS))
            .unwrap_or_default();
        entries.push(serde_json::json!({
            "file": file,
            "task": o.task,
            "algo": o.algo,
            "seed": o.seed,
            "steps": o.steps,
            "train_return": o.train_return,
            "model_free_return": o.model_free_return,
            "model_free_std": o.model_free_std,
            "tree_return": o.tree_return,
            "tree_std": o.tree_std,
            "eval_episodes": o.eval_episodes,
            "commits": commits.lines().collect::<Vec<_>>(),
        }));
    }
    let path = out.join(ZOO).join("manifest.json");
    fs::write(&path, serde_json::to_string_pretty(&entries)? + "\n")
        .with_context(|| format!("writing {}", path.display()))
}

/// A note under the summary table when the runs start from different weight inits: each
/// cell's mean is then over whichever inits its seeds used. Empty when they all agree.
fn mixed_inits(configs: &[ptn_model::Config]) -> String {
    let inits = crate::distinct(configs.iter().map(|c| c.weight_init.to_string()));
    if inits.len() < 2 {
        return String::new();
    }
    let counts: Vec<String> = inits
        .iter()
        .map(|init| {
            let runs = configs
                .iter()
                .filter(|c| c.weight_init.to_string() == *init)
                .count();
            format!("{runs} from {init}")
        })
        .collect();
    format!(
        "\nThese runs start from different weight inits ({}; `results.csv` says each run's): \
         a cell's mean is over whichever its seeds used.\n",
        counts.join(", ")
    )
}

/// The report's account of the zoo: how many of the finished runs have their final policy in
/// `zoo/`, and which have none (a run whose weights were not kept), so that a gap in the zoo
/// is said where the results are, not only noticed by a missing file.
fn zoo_section<'a>(out: &Path, runs: impl Iterator<Item = &'a RunSpec>) -> String {
    let (mut kept, mut missing) = (0, Vec::new());
    for spec in runs {
        if out.join(ZOO).join(spec.zoo_file()).is_file() {
            kept += 1;
        } else {
            missing.push(spec.name());
        }
    }
    let mut md = format!(
        "\n## Model zoo\n\n`{ZOO}/` holds the final policy of {kept} of these {} runs, listed \
         in `{ZOO}/manifest.json`.",
        kept + missing.len()
    );
    if !missing.is_empty() {
        md.push_str(&format!(
            " Without an entry, as their weights were not kept: {}.",
            missing.join(", ")
        ));
    }
    md.push('\n');
    md
}

/// `results.csv`: one row per finished run.
fn results_csv(outcomes: &[(RunSpec, Outcome)], configs: &[ptn_model::Config]) -> Result<String> {
    let mut csv = String::from(
        "task,algo,seed,steps,train_seconds,train_return,model_free_return,model_free_std,\
         tree_return,tree_std,eval_episodes,weight_init\n",
    );
    for ((_, o), config) in outcomes.iter().zip(configs) {
        let opt = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v:.3}"));
        writeln!(
            csv,
            "{},{},{},{},{:.1},{:.3},{:.3},{:.3},{},{},{},{}",
            o.task,
            o.algo,
            o.seed,
            o.steps,
            o.train_seconds,
            o.train_return,
            o.model_free_return,
            o.model_free_std,
            opt(o.tree_return),
            opt(o.tree_std),
            o.eval_episodes,
            config.weight_init
        )?;
    }
    Ok(csv)
}

/// The report's row of one (task, algorithm) cell over its seeds, beside the paper's
/// numbers; returns the cell's bars for the final-returns figure.
fn summary_row(md: &mut String, task: TaskId, algo: Algo, runs: &[&Outcome]) -> Result<Vec<Bar>> {
    let seeds = |f: &dyn Fn(&Outcome) -> Option<f64>| -> Vec<f64> {
        runs.iter().filter_map(|o| f(o)).collect()
    };
    let stat = |xs: &[f64]| (!xs.is_empty()).then(|| mean_std(xs));
    let (train_seeds, model_free_seeds, tree_seeds) = (
        seeds(&|o| Some(o.train_return)),
        seeds(&|o| Some(o.model_free_return)),
        seeds(&|o| o.tree_return),
    );
    let model_free = stat(&model_free_seeds).expect("runs");
    let tree = stat(&tree_seeds);
    let paper_tree = (algo == Algo::Ptn).then(|| paper::branching(task)[3]);
    let paper_mf = paper::model_free(task).and_then(|t| match algo {
        Algo::Ptn => Some(format!("{} / {}", pm(t[0]), pm(t[2]))),
        Algo::Ppn => Some(format!("{} / {}", pm(t[1]), pm(t[3]))),
        Algo::Ppo => None,
    });
    writeln!(
        md,
        "| {task} | {algo} | {} | {} | {} | {} | {} | {} | {} |",
        runs.len(),
        runs[0].steps,
        over_seeds(&train_seeds),
        over_seeds(&model_free_seeds),
        over_seeds(&tree_seeds),
        paper_tree.map_or("–".into(), pm),
        paper_mf.unwrap_or_else(|| "–".into())
    )?;
    let upper = algo.to_string().to_uppercase();
    let bar = |label: String, (mean, std): (f64, f64), reference| Bar {
        label,
        mean,
        std,
        reference,
    };
    let mut bars = vec![bar(format!("{upper} model-free"), model_free, false)];
    if let Some(t) = tree {
        bars.push(bar(format!("{upper} π-Q d2 b5"), t, false));
    }
    if let Some(p) = paper_tree {
        bars.push(bar("paper PTN π-Q b5".into(), p, true));
    }
    Ok(bars)
}

/// Figure 5's lines for one task: each algorithm's training return, mean ± std over seeds.
fn figure5_bands(out: &Path, task: TaskId, outcomes: &[(RunSpec, Outcome)]) -> Result<Vec<Band>> {
    let mut bands = Vec::new();
    for algo in [Algo::Ppo, Algo::Ppn, Algo::Ptn] {
        let runs: Vec<&(RunSpec, Outcome)> = outcomes
            .iter()
            .filter(|(s, _)| s.task == task && s.algo == algo)
            .collect();
        if runs.is_empty() {
            continue;
        }
        let mut per_seed = Vec::new();
        for (spec, _) in &runs {
            per_seed.push(RunDir::open(&out.join("runs").join(spec.name()))?.episode_returns()?);
        }
        let steps = runs.iter().map(|(_, o)| o.steps).max().unwrap_or(1) as f64;
        bands.push(Band {
            label: format!("{} ({} seeds)", algo.to_string().to_uppercase(), runs.len()),
            points: seed_band(&per_seed, steps, 50),
        });
    }
    Ok(bands)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_average_bins_over_seeds_and_carry_empty_bins() {
        let seeds = vec![
            vec![(10.0, 1.0), (20.0, 3.0), (40.0, 5.0)],
            vec![(15.0, 3.0), (35.0, 7.0)],
        ];
        // Bins of width 20: (0, 20], (20, 40].
        let band = seed_band(&seeds, 40.0, 2);
        assert_eq!(band.len(), 2);
        assert_eq!(band[0], (20.0, 2.5, 0.5)); // seed 0: mean(1, 3) = 2; seed 1: 3
        assert_eq!(band[1], (40.0, 6.0, 1.0)); // seed 0: 5; seed 1: 7
        // Seed 1 has nothing in the first of four bins: no point until every seed has one,
        // and an empty later bin repeats the last value.
        let band = seed_band(&[vec![(5.0, 2.0)], vec![(15.0, 4.0)]], 40.0, 4);
        assert_eq!(
            band.iter().map(|p| p.0).collect::<Vec<_>>(),
            [20.0, 30.0, 40.0]
        );
        assert_eq!(band[2], (40.0, 3.0, 1.0));
    }

    #[test]
    fn the_report_notes_runs_of_different_inits() {
        let init =
            |name: &str| ptn_model::Config::load(None, &[format!("weight_init={name}")]).unwrap();
        assert_eq!(mixed_inits(&[init("pytorch"), init("pytorch")]), "");
        let note = mixed_inits(&[init("pytorch"), init("kaiming-relu"), init("pytorch")]);
        assert!(
            note.contains("(1 from kaiming-relu, 2 from pytorch;"),
            "{note}"
        );
    }

    #[test]
    fn the_zoo_section_names_the_runs_without_an_entry() {
        let out = tempfile::tempdir().unwrap();
        fs::create_dir_all(out.path().join(ZOO)).unwrap();
        let spec = |seed| RunSpec {
            task: TaskId::Hopper,
            algo: Algo::Ptn,
            seed,
        };
        let runs = [spec(0), spec(1)];
        fs::write(out.path().join(ZOO).join(runs[0].zoo_file()), b"weights").unwrap();
        let md = zoo_section(out.path(), runs.iter());
        assert!(md.contains("1 of these 2 runs"), "{md}");
        assert!(md.contains("not kept: Hopper-v4-ptn-s1."), "{md}");
        fs::write(out.path().join(ZOO).join(runs[1].zoo_file()), b"weights").unwrap();
        let md = zoo_section(out.path(), runs.iter());
        assert!(
            md.contains("2 of these 2 runs") && !md.contains("not kept"),
            "{md}"
        );
    }

    #[test]
    fn one_seed_shows_its_value_without_a_spread() {
        assert_eq!(over_seeds(&[2828.826]), "2828.8 (one seed)");
        assert_eq!(over_seeds(&[1.0, 3.0]), "2.0 ± 1.0");
        assert_eq!(over_seeds(&[]), "–");
    }

    #[test]
    fn the_grid_rejects_unknown_names() {
        let args = |tasks: &str, algos: &str| {
            Args::try_parse_from(["reproduce", "--tasks", tasks, "--algos", algos]).unwrap()
        };
        assert_eq!(
            grid(&args("Hopper-v4,Swimmer-v4", "ppo,ptn"))
                .unwrap()
                .len(),
            2 * 2 * 3
        );
        let err = grid(&args("Hoppr-v4", "ppo")).unwrap_err().to_string();
        assert!(err.contains("Hoppr-v4"), "{err}");
        let err = grid(&args("Hopper-v4", "dqn")).unwrap_err().to_string();
        assert!(err.contains("dqn"), "{err}");
    }
}
