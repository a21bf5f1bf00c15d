//! `ptn experiment`: the paper's planning tables for a trained model, as Markdown and CSV,
//! next to the paper's own numbers.

use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use ptn_plan::agent::{Agent, mean_std};
use ptn_plan::planner::Backup;
use ptn_plan::tables::{self, BranchingResult};

use crate::paper;

#[derive(Parser)]
pub struct Args {
    #[command(subcommand)]
    table: Table,
}

#[derive(Subcommand)]
enum Table {
    /// Table 1: correlation between π(a|s) and Q⁰(s, a) (d = 1), read four ways: Pearson's r
    /// on π, Pearson's r on log π, Spearman's ρ, and Pearson's r on π against π-Q-backup's Q⁰;
    /// with π against √π as the last one's control (Q⁰ held level).
    Correlation {
        /// Checkpoint file or run folder (PTN or PPN).
        #[arg(long)]
        weights: PathBuf,
        /// States collected with the model-free policy.
        #[arg(long, default_value_t = 10_000)]
        steps: usize,
        /// Uniformly sampled actions per state.
        #[arg(long, default_value_t = 100)]
        actions: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Folder for table1.md and table1.csv.
        #[arg(long, default_value = "results")]
        out: PathBuf,
    },
    /// Table 2: returns of π-Q-backup and Q-backup for b ∈ {1, 2, 3, 5}, d = 2, λ = 0.95.
    Branching {
        /// A model of the task (checkpoint file, run folder or zoo entry); repeat it for
        /// several seeds of one task, and each cell is the mean ± std over the models of their
        /// mean returns, as the paper's over seeds (one model: over its episodes).
        #[arg(long, required = true)]
        weights: Vec<PathBuf>,
        /// Episodes per cell and model.
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=100_000))]
        episodes: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "results")]
        out: PathBuf,
    },
}

pub fn run(args: Args) -> Result<()> {
    match args.table {
        Table::Correlation {
            weights,
            steps,
            actions,
            seed,
            out,
        } => {
            let agent = Agent::load(&weights)?;
            let files = output_files(&out, "table1")?;
            ptn_process::note!(
                "Table 1 on {} (version {}): {steps} states × {actions} uniform actions",
                agent.cfg.env,
                agent.version
            );
            let c = tables::correlation(&agent, steps, actions, seed)?;
            let (paper_mean, paper_var) = paper::correlation(agent.cfg.env);
            let mut md = String::from(
                "| task | model | states × actions | reading | correlation mean | correlation variance | paper mean | paper variance |\n\
                 |---|---|---|---|---:|---:|---:|---:|\n",
            );
            let mut csv = String::from(
                "task,algo,depth,version,states,actions,reading,mean,variance,paper_mean,paper_variance,weight_init\n",
            );
            for (name, key, r) in [
                ("Pearson, π", "pearson_pi", c.density),
                ("Pearson, log π", "pearson_log_pi", c.log_density),
                ("Spearman", "spearman", c.ranks),
                ("Pearson, π against π-Q's Q⁰", "pearson_pi_piq", c.backed_up),
                (
                    "Pearson, π against √π (control)",
                    "pearson_pi_sqrt_pi",
                    c.control,
                ),
            ] {
                let (env, algo, depth, version) = (
                    agent.cfg.env,
                    agent.cfg.algo,
                    agent.cfg.depth,
                    agent.version,
                );
                let (states, per_state) = (c.states, c.actions_per_state);
                md += &format!(
                    "| {env} | {algo} d={depth} (iteration {version}) | {states} × {per_state} | {name} | {:.3} | {:.3} | {paper_mean:.3} | {paper_var:.3} |\n",
                    r.mean, r.variance
                );
                csv += &format!(
                    "{env},{algo},{depth},{version},{states},{per_state},{key},{},{},{paper_mean},{paper_var},{}\n",
                    r.mean, r.variance, agent.cfg.weight_init
                );
            }
            write_outputs(&files, &md, &csv)
        }
        Table::Branching {
            weights,
            episodes,
            seed,
            out,
        } => {
            let episodes = episodes as usize;
            let agents = weights
                .iter()
                .map(|w| Agent::load(w).with_context(|| format!("loading {}", w.display())))
                .collect::<Result<Vec<_>>>()?;
            let first = &agents[0].cfg;
            let task = first.env;
            let kind = |c: &ptn_model::Config| {
                format!("{} {} d={} from {}", c.env, c.algo, c.depth, c.weight_init)
            };
            if let Some((w, other)) = weights
                .iter()
                .zip(&agents)
                .find(|(_, a)| kind(&a.cfg) != kind(first))
            {
                bail!(
                    "{} is a model of {}, {} one of {}: Table 2 averages models of one task, algorithm, depth and weight init",
                    w.display(),
                    kind(&other.cfg),
                    weights[0].display(),
                    kind(first)
                );
            }
            for (i, w) in weights.iter().enumerate() {
                if weights[..i].contains(w) {
                    bail!("{} is given twice: each model counts once", w.display());
                }
            }
            let files = output_files(&out, "table2")?;
            // Per model, per cell (backup × b): the episodes' returns.
            let mut cells: Vec<Vec<BranchingResult>> = Vec::new();
            for (w, agent) in weights.iter().zip(&agents) {
                ptn_process::note!(
                    "Table 2 on {task}, {} (version {}): {episodes} episodes per cell",
                    w.display(),
                    agent.version
                );
                cells.push(tables::branching(
                    agent,
                    &[1, 2, 3, 5],
                    2,
                    0.95,
                    episodes,
                    seed,
                    |r: &BranchingResult| {
                        let (m, s) = mean_std(&r.returns);
                        ptn_process::note!("  {:?} b={}: {m:.1} ± {s:.1}", r.backup, r.branches);
                    },
                )?);
            }
            let paper = paper::branching(task);
            let spread = if agents.len() == 1 {
                "over its episodes"
            } else {
                "over the models' mean returns, divided by their count"
            };
            let mut md = format!(
                "| backup | b | ours (mean ± std {spread}) | paper (mean ± std over seeds) |\n|---|---:|---:|---:|\n"
            );
            let mut csv = String::from(
                "task,backup,branches,models,episodes,mean,std,paper_mean,paper_std,model_means,weight_init\n",
            );
            for (i, first) in cells[0].iter().enumerate() {
                let model_means: Vec<f64> =
                    cells.iter().map(|c| mean_std(&c[i].returns).0).collect();
                let (m, s) = if agents.len() == 1 {
                    mean_std(&first.returns)
                } else {
                    mean_std(&model_means)
                };
                let (pm, ps) = paper[i];
                let name = match first.backup {
                    Backup::PiQ => "π-Q",
                    Backup::Q => "Q",
                };
                md.push_str(&format!(
                    "| {name} | {} | {m:.1} ± {s:.1} | {pm:.1} ± {ps:.1} |\n",
                    first.branches
                ));
                let joined: Vec<String> = model_means.iter().map(|x| format!("{x:.3}")).collect();
                csv.push_str(&format!(
                    "{task},{:?},{},{},{},{m},{s},{pm},{ps},{},{}\n",
                    first.backup,
                    first.branches,
                    agents.len(),
                    first.returns.len(),
                    joined.join(";"),
                    agents[0].cfg.weight_init
                ));
            }
            let models: Vec<String> = weights
                .iter()
                .zip(&agents)
                .map(|(w, a)| {
                    format!(
                        "{} ({} d={}, iteration {})",
                        w.display(),
                        a.cfg.algo,
                        a.cfg.depth,
                        a.version
                    )
                })
                .collect();
            let header = format!(
                "{task}: tree d = 2, λ = 0.95, {episodes} episodes per cell and model, seed {seed}; models: {}\n\n",
                models.join(", ")
            );
            write_outputs(&files, &(header + &md), &csv)
        }
    }
}

/// The files `--out` gets for table `name`, checked before any work (a table can take hours
/// to compute): `--out` and the nearest of its folders that exists must be folders. Nothing
/// is created until the table is written.
fn output_files(out: &Path, name: &str) -> Result<[PathBuf; 2]> {
    let existing = out
        .ancestors()
        .find(|p| p.exists())
        .unwrap_or(Path::new("."));
    if !existing.is_dir() {
        bail!(
            "--out {}: {} is not a folder",
            out.display(),
            existing.display()
        );
    }
    let files = ["md", "csv"].map(|ext| out.join(format!("{name}.{ext}")));
    for file in &files {
        if file.is_dir() {
            bail!("{} is a folder; it cannot hold the table", file.display());
        }
    }
    Ok(files)
}

/// Writes the table's files whole (each replaces an earlier one at once) and prints it.
fn write_outputs(files: &[PathBuf; 2], md: &str, csv: &str) -> Result<()> {
    if let Some(out) = files[0].parent() {
        fs::create_dir_all(out).with_context(|| format!("creating --out {}", out.display()))?;
    }
    for (file, text) in files.iter().zip([md, csv]) {
        ptn_model::checkpoint::write_bytes_atomic(file, text.as_bytes())
            .with_context(|| format!("writing {}", file.display()))?;
    }
    write!(std::io::stdout(), "{md}")?;
    ptn_process::note!("wrote {} and {}", files[0].display(), files[1].display());
    Ok(())
}
