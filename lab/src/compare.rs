//! `ptn compare`: the learning curves of any runs side by side. Runs whose settings differ
//! only in their seed (or in settings that do not change what is learnt, such as threads and
//! checkpoint intervals) are seeds of one group, drawn as the mean ± std over them, one panel
//! a task; each group is named by its algorithm and the settings that set it apart from the
//! task's other groups of that algorithm. Runs still training are read as far as they got.

use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::builder::RangedU64ValueParser;
use ptn_model::Config;
use ptn_model::config::Algo;
use ptn_plan::agent::mean_std;
use ptn_tasks::TaskId;
use ptn_train::plot::{self, Band};
use ptn_train::run::RunDir;
use serde_json::{Map, Value};

use crate::reproduce::{HOW_IT_RUNS, over_seeds, seed_band};

#[derive(clap::Args)]
pub struct Args {
    /// Run folders, or folders holding run folders up to three levels down (`runs`,
    /// `results/reproduce`).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Where the figure goes (PNG).
    #[arg(long, default_value = "compare.png")]
    out: PathBuf,
    /// A run's final return: the mean of its last this many training episodes.
    #[arg(long, default_value_t = 100,
          value_parser = RangedU64ValueParser::<usize>::new().range(1..))]
    last: usize,
}

/// Curve points a band is drawn with.
const BINS: usize = 50;

/// (global step, return) of a run's finished training episodes.
type Returns = Vec<(f64, f64)>;

/// One run as read from its folder.
struct Run {
    path: PathBuf,
    cfg: Config,
    returns: Returns,
    /// Environment steps trained so far.
    steps: u64,
}

/// Runs that are seeds of one experiment.
struct Group {
    task: TaskId,
    /// The settings that define the group (every setting but the seed and [`HOW_IT_RUNS`]).
    key: Map<String, Value>,
    runs: Vec<Run>,
    label: String,
}

pub fn run(args: Args) -> Result<()> {
    let folders = find_runs(&args.runs)?;
    let mut runs = Vec::with_capacity(folders.len());
    for path in folders {
        let run = RunDir::open(&path)?;
        let cfg = Config::load_saved(&run.config_path(), &[])?;
        let returns = run.episode_returns()?;
        let steps = run.trained_steps()?;
        runs.push(Run {
            path,
            cfg,
            returns,
            steps,
        });
    }
    let groups = group(runs)?;
    let mut out = std::io::stdout().lock();
    print_table(&mut out, &groups, args.last)?;
    let mut panels = Vec::new();
    for task in crate::distinct(groups.iter().map(|g| g.task.name())) {
        let bands: Vec<Band> = groups
            .iter()
            .filter(|g| g.task.name() == task)
            .filter_map(band)
            .collect();
        if !bands.is_empty() {
            panels.push((task.to_owned(), bands));
        }
    }
    if panels.is_empty() {
        bail!("no run has finished an episode yet: there is no curve to draw");
    }
    let title = "episode return, mean ± std over seeds";
    if let [(task, bands)] = &panels[..] {
        plot::band_figure(
            &args.out,
            &format!("{task}: {title}"),
            "episode return",
            bands,
        )?;
    } else {
        plot::band_panels(&args.out, title, "episode return", &panels)?;
    }
    writeln!(out, "wrote {}", args.out.display())?;
    Ok(())
}

/// How deep below a named folder run folders are looked for (`results/reproduce` holds its
/// runs two levels down, in `runs/`).
const SEARCH_DEPTH: usize = 3;

/// The run folders `paths` name: each a run folder itself, or a folder holding run folders
/// up to [`SEARCH_DEPTH`] levels down (none is looked for inside a run folder); sorted, each
/// once.
fn find_runs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut found = BTreeSet::new();
    for path in paths {
        if !path.exists() {
            bail!("{}: no such folder", path.display());
        }
        if !path.is_dir() {
            bail!("{} is a file, not a run folder", path.display());
        }
        if runs_below(path, SEARCH_DEPTH, &mut found)? == 0 {
            bail!(
                "{} is no run folder (no config.toml) and holds none",
                path.display()
            );
        }
    }
    Ok(found.into_iter().collect())
}

/// Adds `dir`, when it is a run folder, or else the run folders below it, `depth` levels at
/// most; returns how many it met (a run already found counts too).
fn runs_below(dir: &Path, depth: usize, found: &mut BTreeSet<PathBuf>) -> Result<usize> {
    if dir.join("config.toml").is_file() {
        // One run named twice (`runs/a`, `./runs/a/`) is one run.
        let canonical = dir
            .canonicalize()
            .with_context(|| format!("reading {}", dir.display()))?;
        found.insert(canonical);
        return Ok(1);
    }
    if depth == 0 {
        return Ok(0);
    }
    let mut met = 0;
    let entries = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
    for entry in entries {
        let child = entry
            .with_context(|| format!("reading {}", dir.display()))?
            .path();
        if child.is_dir() {
            met += runs_below(&child, depth - 1, found)?;
        }
    }
    Ok(met)
}

/// The settings of `cfg` that define its group.
fn group_key(cfg: &Config) -> Result<Map<String, Value>> {
    let Value::Object(mut settings) = serde_json::to_value(cfg)? else {
        bail!("a configuration serialises as a table");
    };
    // Runs that differ only in these are seeds of one group.
    for name in HOW_IT_RUNS.iter().chain(&["seed"]) {
        settings.remove(*name);
    }
    if cfg.algo == Algo::Ppo {
        // PPO has no training depth: the setting is there, and ignored.
        settings.remove("depth");
    }
    Ok(settings)
}

/// Groups `runs` into seeds of one experiment, names each group, and orders the groups by
/// task and name.
fn group(runs: Vec<Run>) -> Result<Vec<Group>> {
    let mut groups: Vec<Group> = Vec::new();
    for run in runs {
        let key = group_key(&run.cfg)?;
        match groups.iter_mut().find(|g| g.key == key) {
            Some(g) => g.runs.push(run),
            None => groups.push(Group {
                task: run.cfg.env,
                key,
                runs: vec![run],
                label: String::new(),
            }),
        }
    }
    let labels: Vec<String> = groups.iter().map(|g| label(g, &groups)).collect();
    for (g, label) in groups.iter_mut().zip(labels) {
        g.label = label;
    }
    groups.sort_by(|a, b| (a.task.name(), &a.label).cmp(&(b.task.name(), &b.label)));
    Ok(groups)
}

/// `g`'s algorithm (with its depth) and each setting in which it differs from another group
/// of its task and algorithm (algorithms have defaults of their own: those are not named).
fn label(g: &Group, groups: &[Group]) -> String {
    let cfg = &g.runs[0].cfg;
    let mut label = cfg.algo.to_string().to_uppercase();
    if cfg.algo != Algo::Ppo {
        label += &format!(" d={}", cfg.depth);
    }
    let siblings: Vec<&Group> = groups
        .iter()
        .filter(|o| o.task == g.task && o.runs[0].cfg.algo == cfg.algo)
        .collect();
    for (name, value) in &g.key {
        if matches!(name.as_str(), "env" | "algo" | "depth") {
            continue;
        }
        if siblings.iter().any(|o| o.key.get(name) != Some(value)) {
            let shown = match value {
                Value::String(s) => s.clone(),
                v => v.to_string(),
            };
            label += &format!(" {name}={shown}");
        }
    }
    label
}

/// The runs of `g` that finished an episode, each cut at the steps the least trained of them
/// reached (so every seed counts up to the same step), with that step; `None` when none did.
fn common_stretch(g: &Group) -> Option<(Vec<Returns>, u64)> {
    let started: Vec<&Run> = g.runs.iter().filter(|r| !r.returns.is_empty()).collect();
    let steps = started.iter().map(|r| r.steps).min()?;
    let cut = started
        .iter()
        .map(|r| {
            r.returns
                .iter()
                .copied()
                .filter(|(step, _)| *step <= steps as f64)
                .collect()
        })
        .collect();
    Some((cut, steps))
}

/// The mean return of the last `last` episodes of each run that finished one, given the runs
/// cut at their group's common step.
fn final_returns(runs: &[Returns], last: usize) -> Vec<f64> {
    runs.iter()
        .filter(|returns| !returns.is_empty())
        .map(|returns| {
            let tail = &returns[returns.len().saturating_sub(last)..];
            mean_std(&tail.iter().map(|(_, ret)| *ret).collect::<Vec<_>>()).0
        })
        .collect()
}

/// The group's curve over its runs that finished an episode, up to their common step;
/// `None` when none has.
fn band(g: &Group) -> Option<Band> {
    let (within, steps) = common_stretch(g)?;
    let points = seed_band(&within, steps as f64, BINS);
    let seeds = match within.len() {
        1 => "1 seed".to_owned(),
        n => format!("{n} seeds"),
    };
    (!points.is_empty()).then(|| Band {
        label: format!("{} ({seeds})", g.label),
        points,
    })
}

/// The seeds that more than one run of `g` trained with: the same run given twice, or the
/// same experiment in two folders.
fn repeated_seeds(g: &Group) -> Vec<u64> {
    let seeds: Vec<u64> = g.runs.iter().map(|r| r.cfg.seed).collect();
    crate::distinct(
        seeds
            .iter()
            .copied()
            .filter(|s| seeds.iter().filter(|t| *t == s).count() > 1),
    )
}

/// One line a group: its runs, the steps the least trained of its started runs reached, and
/// the mean ± std over its runs of their final returns up to that step.
fn print_table(out: &mut impl Write, groups: &[Group], last: usize) -> std::io::Result<()> {
    let header = format!("return (last {last} episodes)");
    let tasks = groups
        .iter()
        .map(|g| g.task.name().len())
        .max()
        .unwrap_or(0);
    let width = groups
        .iter()
        .map(|g| g.label.len())
        .max()
        .unwrap_or(0)
        .max(5);
    writeln!(
        out,
        "{:<tasks$} {:<width$} {:>5} {:>10}  {header}",
        "task", "group", "runs", "steps"
    )?;
    for g in groups {
        let (runs, steps) = common_stretch(g).unwrap_or_default();
        let returns = final_returns(&runs, last);
        writeln!(
            out,
            "{:<tasks$} {:<width$} {:>5} {:>10}  {}",
            g.task.name(),
            g.label,
            g.runs.len(),
            steps,
            over_seeds(&returns)
        )?;
        for r in g.runs.iter().filter(|r| r.returns.is_empty()) {
            writeln!(out, "  {}: no finished episode yet", r.path.display())?;
        }
        for seed in repeated_seeds(g) {
            let paths: Vec<String> = g
                .runs
                .iter()
                .filter(|r| r.cfg.seed == seed)
                .map(|r| r.path.display().to_string())
                .collect();
            writeln!(
                out,
                "  seed {seed} counts {} times, as {}",
                paths.len(),
                paths.join(" and ")
            )?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(cfg: Config, returns: &[f64]) -> Run {
        Run {
            path: PathBuf::from(format!("{}-{}-s{}", cfg.env, cfg.algo, cfg.seed)),
            returns: returns
                .iter()
                .enumerate()
                .map(|(i, r)| ((i + 1) as f64 * 100.0, *r))
                .collect(),
            steps: 100 * returns.len() as u64,
            cfg,
        }
    }

    fn config(algo: Algo, seed: u64) -> Config {
        Config {
            algo,
            seed,
            ..Config::default()
        }
    }

    #[test]
    fn seeds_form_one_group_named_by_what_sets_it_apart() {
        let mut fast = config(Algo::Ptn, 0);
        fast.learning_rate *= 10.0;
        let mut threads = config(Algo::Ppo, 1);
        threads.update_threads = 2;
        let groups = group(vec![
            run(config(Algo::Ppo, 0), &[1.0, 3.0]),
            run(threads, &[5.0, 7.0]),
            run(config(Algo::Ptn, 0), &[2.0]),
            run(fast, &[4.0]),
        ])
        .unwrap();
        let labels: Vec<(&str, usize)> = groups
            .iter()
            .map(|g| (g.label.as_str(), g.runs.len()))
            .collect();
        let lr = config(Algo::Ptn, 0).learning_rate;
        let (slow, fast) = (
            format!("PTN d=2 learning_rate={lr}"),
            format!("PTN d=2 learning_rate={}", lr * 10.0),
        );
        assert_eq!(labels, [("PPO", 2), (&slow, 1), (&fast, 1)]);
        // The last episode of each seed, averaged over seeds.
        let (cut, _) = common_stretch(&groups[0]).unwrap();
        assert_eq!(final_returns(&cut, 1), [3.0, 7.0]);
        assert_eq!(final_returns(&cut, 2), [2.0, 6.0]);
        assert!(repeated_seeds(&groups[0]).is_empty());
        // PPO has no depth: runs that differ in it alone are seeds of one group.
        let mut deeper = config(Algo::Ppo, 1);
        deeper.depth = 5;
        let groups = group(vec![run(config(Algo::Ppo, 0), &[1.0]), run(deeper, &[2.0])]).unwrap();
        assert_eq!(groups.len(), 1);
        // One experiment found twice counts its seed twice, and says so.
        let twice = group(vec![
            run(config(Algo::Ppo, 0), &[1.0]),
            run(config(Algo::Ppo, 0), &[1.0]),
        ]);
        assert_eq!(repeated_seeds(&twice.unwrap()[0]), [0]);
    }

    #[test]
    fn a_group_is_drawn_over_the_steps_all_its_seeds_reached() {
        // Seed 0 goes on past seed 1's last episode (step 400), with returns left out.
        let longer: Vec<f64> = (0..10).map(|i| if i < 4 { 1.0 } else { 9.0 }).collect();
        let groups = group(vec![
            run(config(Algo::Ppo, 0), &longer),
            run(config(Algo::Ppo, 1), &[3.0; 4]),
        ])
        .unwrap();
        let drawn = band(&groups[0]).expect("both seeds finished episodes");
        assert_eq!(drawn.label, "PPO (2 seeds)");
        let last = drawn.points.last().unwrap();
        assert_eq!(*last, (400.0, 2.0, 1.0));
        // The final returns stop where the curve does: seed 0's later 9s are left out.
        let (cut, _) = common_stretch(&groups[0]).unwrap();
        assert_eq!(final_returns(&cut, 1), [1.0, 3.0]);
        let unstarted = group(vec![run(config(Algo::Ppo, 1), &[])]).unwrap();
        assert!(band(&unstarted[0]).is_none(), "nothing to draw");
        // A seed that has not finished an episode yet is left out of its group's curve.
        let partly = group(vec![
            run(config(Algo::Ppo, 0), &[1.0, 2.0]),
            run(config(Algo::Ppo, 1), &[]),
        ])
        .unwrap();
        let drawn = band(&partly[0]).expect("one seed has episodes");
        assert_eq!(drawn.label, "PPO (1 seed)");
        assert_eq!(*drawn.points.last().unwrap(), (200.0, 2.0, 0.0));
    }
}
