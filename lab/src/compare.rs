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

use crate::reproduce::{over_seeds, seed_band};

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

/// Settings that do not change what a run learns (or only the order of float additions):
/// runs that differ only in these, and in the seed, are seeds of one group.
const NOT_WHAT_IS_LEARNT: [&str; 6] = [
    "seed",
    "checkpoint_every",
    "eval_every",
    "eval_episodes",
    "torch_threads",
    "update_threads",
];

/// Curve points a band is drawn with.
const BINS: usize = 50;

/// One run as read from its folder.
struct Run {
    path: PathBuf,
    cfg: Config,
    /// (global step, return) of every finished training episode.
    returns: Vec<(f64, f64)>,
    /// Environment steps trained so far.
    steps: u64,
}

/// Runs that are seeds of one experiment.
struct Group {
    task: TaskId,
    /// The settings that define the group (every setting but [`NOT_WHAT_IS_LEARNT`]).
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
        let before = found.len();
        runs_below(path, SEARCH_DEPTH, &mut found)?;
        if found.len() == before {
            bail!(
                "{} is no run folder (no config.toml) and holds none",
                path.display()
            );
        }
    }
    Ok(found.into_iter().collect())
}

/// Adds `dir`, when it is a run folder, or else the run folders below it, `depth` levels at
/// most.
fn runs_below(dir: &Path, depth: usize, found: &mut BTreeSet<PathBuf>) -> Result<()> {
    if dir.join("config.toml").is_file() {
        found.insert(dir.to_owned());
        return Ok(());
    }
    if depth == 0 {
        return Ok(());
    }
    let entries = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
    for entry in entries {
        let child = entry
            .with_context(|| format!("reading {}", dir.display()))?
            .path();
        if child.is_dir() {
            runs_below(&child, depth - 1, found)?;
        }
    }
    Ok(())
}

/// The settings of `cfg` that define its group.
fn group_key(cfg: &Config) -> Result<Map<String, Value>> {
    let Value::Object(mut settings) = serde_json::to_value(cfg)? else {
        bail!("a configuration serialises as a table");
    };
    for name in NOT_WHAT_IS_LEARNT {
        settings.remove(name);
    }
    Ok(settings)
}

/// Groups `runs` (in their order) into seeds of one experiment and names each group.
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

/// The mean return of the last `last` episodes of each run that finished one.
fn final_returns(g: &Group, last: usize) -> Vec<f64> {
    g.runs
        .iter()
        .filter(|r| !r.returns.is_empty())
        .map(|r| {
            let tail = &r.returns[r.returns.len().saturating_sub(last)..];
            mean_std(&tail.iter().map(|(_, ret)| *ret).collect::<Vec<_>>()).0
        })
        .collect()
}

/// The group's curve over its runs that finished an episode, up to the steps every one of
/// them reached; `None` when none has.
fn band(g: &Group) -> Option<Band> {
    let per_seed: Vec<&[(f64, f64)]> = g
        .runs
        .iter()
        .map(|r| &r.returns[..])
        .filter(|returns| !returns.is_empty())
        .collect();
    let steps = per_seed
        .iter()
        .filter_map(|returns| returns.last().map(|(step, _)| *step))
        .reduce(f64::min)?;
    let within: Vec<Vec<(f64, f64)>> = per_seed
        .iter()
        .map(|returns| {
            returns
                .iter()
                .copied()
                .filter(|(s, _)| *s <= steps)
                .collect()
        })
        .collect();
    let points = seed_band(&within, steps, BINS);
    let seeds = match within.len() {
        1 => "1 seed".to_owned(),
        n => format!("{n} seeds"),
    };
    (!points.is_empty()).then(|| Band {
        label: format!("{} ({seeds})", g.label),
        points,
    })
}

/// One line a group: its runs, the steps the least trained of them reached, and the mean ±
/// std over its runs of their final returns.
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
        let returns = final_returns(g, last);
        let steps = g.runs.iter().map(|r| r.steps).min().unwrap_or(0);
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
            run(threads, &[5.0]),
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
        assert_eq!(final_returns(&groups[0], 1), [3.0, 5.0]);
        assert_eq!(final_returns(&groups[0], 2), [2.0, 5.0]);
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
