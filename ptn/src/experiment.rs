//! `ptn experiment`: the paper's planning tables for a trained model, as Markdown and CSV,
//! next to the paper's own numbers.

use std::fs;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use ptn_rl::agent::{Agent, mean_std};
use ptn_rl::experiments::{self, BranchingResult};
use ptn_rl::planner::Backup;
use ptn_tasks::TaskId;

#[derive(Parser)]
pub struct Args {
    #[command(subcommand)]
    table: Table,
}

#[derive(Subcommand)]
enum Table {
    /// Table 1: correlation between π(a|s) and Q⁰(s, a) (d = 1).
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
        #[arg(long)]
        weights: PathBuf,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "results")]
        out: PathBuf,
    },
}

/// Table 1 of the paper: (sample correlation mean, variance), PPN after 200k steps.
fn paper_correlation(task: TaskId) -> (f64, f64) {
    match task {
        TaskId::Hopper => (0.937, 0.018),
        TaskId::Walker2d => (0.971, 0.017),
        TaskId::Swimmer => (0.945, 0.016),
        TaskId::HalfCheetah => (0.968, 0.018),
        TaskId::InvertedPendulum => (0.969, 0.008),
        TaskId::InvertedDoublePendulum => (0.971, 0.005),
        TaskId::Humanoid => (0.934, 0.022),
        TaskId::Ant => (0.972, 0.019),
    }
}

/// Table 2 of the paper: mean ± std for π-Q (b = 1, 2, 3, 5) then Q (b = 1, 2, 3, 5).
fn paper_branching(task: TaskId) -> [(f64, f64); 8] {
    match task {
        TaskId::Hopper => [
            (2296.8, 403.6),
            (2784.4, 357.8),
            (2981.3, 306.7),
            (3083.5, 244.1),
            (2155.9, 343.9),
            (1763.0, 431.9),
            (1400.8, 423.5),
            (1103.4, 398.1),
        ],
        TaskId::Walker2d => [
            (3442.7, 182.0),
            (4080.3, 295.5),
            (4189.1, 355.9),
            (4253.8, 334.3),
            (3381.5, 378.3),
            (3539.7, 517.6),
            (3160.7, 743.5),
            (2722.8, 1033.0),
        ],
        TaskId::Swimmer => [
            (102.1, 28.4),
            (105.6, 29.2),
            (106.6, 29.2),
            (107.5, 29.2),
            (89.5, 35.1),
            (88.6, 34.4),
            (84.5, 32.0),
            (75.5, 30.9),
        ],
        TaskId::HalfCheetah => [
            (4082.1, 659.9),
            (4346.3, 649.1),
            (4459.8, 638.8),
            (4555.0, 643.6),
            (3435.8, 742.4),
            (3501.7, 748.2),
            (3526.3, 734.5),
            (3467.7, 741.1),
        ],
        TaskId::InvertedPendulum => [
            (1000.0, 0.0),
            (1000.0, 0.0),
            (1000.0, 0.0),
            (1000.0, 0.0),
            (995.2, 9.6),
            (998.7, 2.6),
            (998.6, 2.8),
            (998.2, 3.6),
        ],
        TaskId::InvertedDoublePendulum => [
            (6301.4, 299.8),
            (9347.6, 0.2),
            (9353.2, 0.2),
            (9356.9, 0.1),
            (6286.6, 308.4),
            (9244.3, 64.5),
            (9159.7, 225.1),
            (7929.4, 1498.2),
        ],
        TaskId::Ant => [
            (1730.3, 225.7),
            (2109.3, 329.7),
            (2183.2, 324.8),
            (2370.0, 371.3),
            (1946.4, 266.1),
            (2047.1, 202.7),
            (2078.5, 197.5),
            (2013.3, 279.1),
        ],
        TaskId::Humanoid => [
            (747.8, 280.7),
            (788.0, 355.6),
            (817.8, 410.5),
            (895.5, 566.3),
            (933.1, 432.9),
            (957.3, 449.2),
            (919.2, 345.9),
            (859.8, 272.9),
        ],
    }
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
            eprintln!(
                "Table 1 on {} (version {}): {steps} states × {actions} uniform actions",
                agent.cfg.env, agent.version
            );
            let c = experiments::correlation(&agent, steps, actions, seed)?;
            let (paper_mean, paper_var) = paper_correlation(agent.cfg.env);
            let md = format!(
                "| task | model | states × actions | correlation mean | correlation variance | paper mean | paper variance |\n\
                 |---|---|---|---:|---:|---:|---:|\n\
                 | {} | {} d={} (iteration {}) | {} × {} | {:.3} | {:.3} | {paper_mean:.3} | {paper_var:.3} |\n",
                agent.cfg.env,
                agent.cfg.algo,
                agent.cfg.depth,
                agent.version,
                c.states,
                c.actions_per_state,
                c.mean,
                c.variance
            );
            let csv = format!(
                "task,algo,depth,version,states,actions,mean,variance,paper_mean,paper_variance\n{},{},{},{},{},{},{},{},{paper_mean},{paper_var}\n",
                agent.cfg.env,
                agent.cfg.algo,
                agent.cfg.depth,
                agent.version,
                c.states,
                c.actions_per_state,
                c.mean,
                c.variance
            );
            write_outputs(&out, "table1", &md, &csv)
        }
        Table::Branching {
            weights,
            episodes,
            seed,
            out,
        } => {
            let agent = Agent::load(&weights)?;
            eprintln!(
                "Table 2 on {} (version {}): {episodes} episodes per cell",
                agent.cfg.env, agent.version
            );
            let results = experiments::branching(
                &agent,
                &[1, 2, 3, 5],
                2,
                0.95,
                episodes,
                seed,
                |r: &BranchingResult| {
                    let (m, s) = mean_std(&r.returns);
                    eprintln!("  {:?} b={}: {m:.1} ± {s:.1}", r.backup, r.branches);
                },
            )?;
            let paper = paper_branching(agent.cfg.env);
            let mut md = String::from(
                "| backup | b | ours (mean ± std) | paper (mean ± std) |\n|---|---:|---:|---:|\n",
            );
            let mut csv =
                String::from("task,backup,branches,episodes,mean,std,paper_mean,paper_std\n");
            for (i, r) in results.iter().enumerate() {
                let (m, s) = mean_std(&r.returns);
                let (pm, ps) = paper[i];
                let name = match r.backup {
                    Backup::PiQ => "π-Q",
                    Backup::Q => "Q",
                };
                md.push_str(&format!(
                    "| {name} | {} | {m:.1} ± {s:.1} | {pm:.1} ± {ps:.1} |\n",
                    r.branches
                ));
                csv.push_str(&format!(
                    "{},{:?},{},{},{m},{s},{pm},{ps}\n",
                    agent.cfg.env,
                    r.backup,
                    r.branches,
                    r.returns.len()
                ));
            }
            let header = format!(
                "{} {} d={} (iteration {}), tree d = 2, λ = 0.95, {episodes} episodes per cell, seed {seed}\n\n",
                agent.cfg.env, agent.cfg.algo, agent.cfg.depth, agent.version
            );
            write_outputs(&out, "table2", &(header + &md), &csv)
        }
    }
}

fn write_outputs(out: &std::path::Path, name: &str, md: &str, csv: &str) -> Result<()> {
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    fs::write(out.join(format!("{name}.md")), md)?;
    fs::write(out.join(format!("{name}.csv")), csv)?;
    print!("{md}");
    eprintln!("wrote {0}/{name}.md and {0}/{name}.csv", out.display());
    Ok(())
}
