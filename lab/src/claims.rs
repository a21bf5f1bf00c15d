//! The paper's claims checked against the committed numbers: for each claim and task a
//! verdict (reproduces, within noise, does not) computed from the grid's runs and the planning
//! tables' CSVs, with the numbers behind it. A claimed difference is "within noise" when it
//! is no larger than twice its standard error over seeds (or models, or states).

use std::collections::HashMap;
use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use ptn_model::Algo;
use ptn_tasks::TaskId;

use crate::paper;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Verdict {
    DoesNot,
    WithinNoise,
    Reproduces,
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Verdict::Reproduces => "reproduces",
            Verdict::WithinNoise => "within noise",
            Verdict::DoesNot => "does not",
        })
    }
}

/// What one seed's run of the grid scored.
pub struct SeedReturns {
    /// The last 100 training episodes' mean.
    pub train: f64,
    /// The mean action on fresh episodes.
    pub model_free: f64,
    /// PTN's π-Q d2 b5 on fresh episodes.
    pub tree: Option<f64>,
}

/// One task's reading of one claim.
#[derive(Debug)]
pub struct Finding {
    pub verdict: Verdict,
    /// The numbers behind the verdict, for the report.
    pub numbers: String,
}

/// Whether a difference the claim says is positive is so beyond twice its standard error.
fn ordered(diff: f64, se: f64) -> Verdict {
    if diff.abs() <= 2.0 * se {
        Verdict::WithinNoise
    } else if diff > 0.0 {
        Verdict::Reproduces
    } else {
        Verdict::DoesNot
    }
}

/// Mean and standard error of the mean (sample std / √n); one value has no known noise, so its
/// error is infinite and every difference from it is within noise.
fn mean_se(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, f64::INFINITY);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

fn signed((diff, se): (f64, f64)) -> String {
    if se.is_finite() {
        format!("{diff:+.1} ± {se:.1}")
    } else {
        format!("{diff:+.1} (one seed: no error known)")
    }
}

/// A setting's seeds against a baseline's in one cell: the difference of the means (this
/// setting's less the baseline's) with its standard error, the two errors combined. Higher or
/// lower counts only beyond twice that error, as every verdict here.
pub fn against_baseline(setting: &[f64], baseline: &[f64]) -> (Shift, String) {
    let (ours, theirs) = (mean_se(setting), mean_se(baseline));
    let gap = (ours.0 - theirs.0, ours.1.hypot(theirs.1));
    let shift = match ordered(gap.0, gap.1) {
        Verdict::Reproduces => Shift::Higher,
        Verdict::WithinNoise => Shift::WithinNoise,
        Verdict::DoesNot => Shift::Lower,
    };
    (shift, signed(gap))
}

/// Where a setting's return lies against its baseline's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shift {
    Lower,
    WithinNoise,
    Higher,
}

impl std::fmt::Display for Shift {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Shift::Higher => "higher",
            Shift::WithinNoise => "within noise",
            Shift::Lower => "lower",
        })
    }
}

/// Figure 5: PTN ≥ PPN ≥ PPO in training return (the last 100 training episodes of each seed,
/// as the figure plots). The weaker of the two comparisons decides.
pub fn figure5(ptn: &[f64], ppn: &[f64], ppo: &[f64]) -> Finding {
    let (ptn, ppn, ppo) = (mean_se(ptn), mean_se(ppn), mean_se(ppo));
    let gap = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0, a.1.hypot(b.1));
    let (upper, lower) = (gap(ptn, ppn), gap(ppn, ppo));
    Finding {
        verdict: ordered(upper.0, upper.1).min(ordered(lower.0, lower.1)),
        numbers: format!(
            "PTN {:.1}, PPN {:.1}, PPO {:.1}; PTN − PPN {}, PPN − PPO {}",
            ptn.0,
            ppn.0,
            ppo.0,
            signed(upper),
            signed(lower)
        ),
    }
}

/// PTN's π-Q d2 b5 on the grid against the paper's Table 2 figure: at or above the paper's mean
/// less one paper std reproduces it.
pub fn table2_magnitude(task: TaskId, tree: &[f64]) -> Finding {
    let (ours, se) = mean_se(tree);
    let (paper_mean, paper_std) = paper::branching(task)[3];
    let verdict = if ours >= paper_mean - paper_std {
        Verdict::Reproduces
    } else if paper_mean - paper_std - ours <= 2.0 * se {
        Verdict::WithinNoise
    } else {
        Verdict::DoesNot
    };
    Finding {
        verdict,
        numbers: format!("ours {ours:.1}, paper {paper_mean:.1} ± {paper_std:.1}"),
    }
}

/// One cell of a `table2.csv`: each model's mean return.
fn table2_cell(rows: &[Row], backup: &str, branches: &str) -> Result<Vec<f64>> {
    let row = rows
        .iter()
        .find(|r| r.get("backup") == Some(backup) && r.get("branches") == Some(branches))
        .with_context(|| format!("no {backup} b = {branches} row"))?;
    row.field("model_means")?
        .split(';')
        .map(|m| {
            m.parse()
                .with_context(|| format!("model_means: {m:?} is not a number"))
        })
        .collect()
}

/// A difference between two cells of the same models, paired model by model.
fn paired(high: &[f64], low: &[f64]) -> Result<(f64, f64)> {
    if high.len() != low.len() {
        bail!(
            "cells of {} and {} models cannot be paired",
            high.len(),
            low.len()
        );
    }
    let diffs: Vec<f64> = high.iter().zip(low).map(|(h, l)| h - l).collect();
    Ok(mean_se(&diffs))
}

/// Table 2: π-Q with b = 5 beats b = 1 (more branches help when sampled from π and weighted by
/// it), and Q-backup falls from b = 1 to b = 5; both paired over the task's models.
pub fn table2(rows: &[Row]) -> Result<(Finding, Finding)> {
    let models = table2_cell(rows, "PiQ", "1")?.len();
    let pi_q = paired(
        &table2_cell(rows, "PiQ", "5")?,
        &table2_cell(rows, "PiQ", "1")?,
    )?;
    let q = paired(&table2_cell(rows, "Q", "1")?, &table2_cell(rows, "Q", "5")?)?;
    Ok((
        Finding {
            verdict: ordered(pi_q.0, pi_q.1),
            numbers: format!("b5 − b1 {} over {models} models", signed(pi_q)),
        },
        Finding {
            verdict: ordered(q.0, q.1),
            numbers: format!("b1 − b5 {} over {models} models", signed(q)),
        },
    ))
}

/// How near the paper's mean a correlation must come to count as reproducing it.
const CORRELATION_TOLERANCE: f64 = 0.05;

/// Table 1: the correlation of π with Q⁰ reaches the paper's magnitude (within
/// [`CORRELATION_TOLERANCE`]), read as ours on Pearson over π (the literal reading); the other
/// readings are listed beside it.
pub fn table1(task: TaskId, rows: &[Row]) -> Result<Finding> {
    let reading = |name: &str| -> Result<(f64, f64, f64)> {
        let row = rows
            .iter()
            .find(|r| r.get("reading") == Some(name))
            .with_context(|| format!("no {name} row"))?;
        Ok((
            row.number("mean")?,
            row.number("variance")?,
            row.number("states")?,
        ))
    };
    let (ours, variance, states) = reading("pearson_pi")?;
    ensure!(
        states >= 1.0,
        "the pearson_pi row averages over {states} states; a correlation needs at least one"
    );
    let (paper_mean, paper_variance) = paper::correlation(task);
    // The paper also averaged over 10 000 states.
    let se = (variance / states + paper_variance / 10_000.0).sqrt();
    let gap = (ours - paper_mean).abs();
    let verdict = if gap <= CORRELATION_TOLERANCE || ours > paper_mean {
        Verdict::Reproduces
    } else if gap <= CORRELATION_TOLERANCE + 2.0 * se {
        Verdict::WithinNoise
    } else {
        Verdict::DoesNot
    };
    // Tables written before the π-Q reading and its control existed lack their rows.
    let mut backed_up = String::new();
    for (key, label) in [
        ("pearson_pi_piq", "π against π-Q's Q⁰"),
        ("pearson_pi_sqrt_pi", "π against √π"),
    ] {
        if rows.iter().any(|r| r.get("reading") == Some(key)) {
            let _ = write!(backed_up, ", {label} {:.3}", reading(key)?.0);
        }
    }
    Ok(Finding {
        verdict,
        numbers: format!(
            "Pearson π {ours:.3} (log π {:.3}, Spearman {:.3}{backed_up}); paper {paper_mean:.3}",
            reading("pearson_log_pi")?.0,
            reading("spearman")?.0
        ),
    })
}

/// Table 3: β keeps PTN's model-free return steadier across training depths than PPN's. Each
/// algorithm's spread is the gap between its best and worst depth (mean over seeds); the claim
/// holds when PPN's spread exceeds PTN's. `depths[i]` is (depth, PTN's seeds, PPN's seeds).
pub fn depth_stability(depths: &[(usize, Vec<f64>, Vec<f64>)]) -> Option<Finding> {
    let measured: Vec<_> = depths
        .iter()
        .filter(|(_, ptn, ppn)| !ptn.is_empty() && !ppn.is_empty())
        .map(|(d, ptn, ppn)| (*d, mean_se(ptn), mean_se(ppn)))
        .collect();
    if measured.len() < 2 {
        return None;
    }
    let ptn = spread(measured.iter().map(|m| m.1));
    let ppn = spread(measured.iter().map(|m| m.2));
    let diff = (ppn.0 - ptn.0, ptn.1.hypot(ppn.1));
    let cells: Vec<String> = measured
        .iter()
        .map(|(d, ptn, ppn)| format!("d = {d}: PTN {:.1}, PPN {:.1}", ptn.0, ppn.0))
        .collect();
    Some(Finding {
        verdict: ordered(diff.0, diff.1),
        numbers: format!(
            "{}; spread PTN {:.1}, PPN {:.1}, PPN − PTN {}",
            cells.join("; "),
            ptn.0,
            ppn.0,
            signed(diff)
        ),
    })
}

/// The gap between the highest and lowest of (mean, standard error) cells, with its error.
fn spread(cells: impl Iterator<Item = (f64, f64)> + Clone) -> (f64, f64) {
    let by_mean = |a: &(f64, f64), b: &(f64, f64)| a.0.total_cmp(&b.0);
    let high = cells.clone().max_by(by_mean).expect("cells");
    let low = cells.min_by(by_mean).expect("cells");
    (high.0 - low.0, high.1.hypot(low.1))
}

/// A CSV row by column name (the tables' CSVs quote nothing and hold no commas in fields).
pub struct Row {
    file: String,
    fields: HashMap<String, String>,
}

impl Row {
    fn get(&self, column: &str) -> Option<&str> {
        self.fields.get(column).map(String::as_str)
    }

    /// The weight init the row says its models started from; `None` for a table written
    /// before its `weight_init` column existed.
    fn weight_init(&self) -> Option<&str> {
        self.get("weight_init").filter(|i| !i.is_empty())
    }

    fn field(&self, column: &str) -> Result<&str> {
        self.get(column)
            .with_context(|| format!("{}: no column {column}", self.file))
    }

    fn number(&self, column: &str) -> Result<f64> {
        let text = self.field(column)?;
        text.parse()
            .with_context(|| format!("{}: {column} {text:?} is not a number", self.file))
    }
}

/// The rows of `path`, or `None` when there is no such file.
pub fn read_csv(path: &Path) -> Result<Option<Vec<Row>>> {
    let text = match fs::read_to_string(path) {
        Ok(text) => text,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(err) => return Err(err).with_context(|| format!("reading {}", path.display())),
    };
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let file = path.display().to_string();
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate().filter(|(_, l)| !l.is_empty()) {
        let values: Vec<&str> = line.split(',').collect();
        if values.len() != header.len() {
            bail!(
                "{file}: line {} has {} fields, the header {}",
                i + 2,
                values.len(),
                header.len()
            );
        }
        let fields = header
            .iter()
            .zip(values)
            .map(|(h, v)| (h.to_string(), v.to_owned()))
            .collect();
        rows.push(Row {
            file: file.clone(),
            fields,
        });
    }
    Ok(Some(rows))
}

/// One claim's section of the report: a line per task and a count of the verdicts.
struct Section {
    title: &'static str,
    lines: String,
    counts: [usize; 3],
    unmeasured: Vec<String>,
}

impl Section {
    fn new(title: &'static str) -> Section {
        Section {
            title,
            lines: String::new(),
            counts: [0; 3],
            unmeasured: Vec::new(),
        }
    }

    fn add(&mut self, task: TaskId, finding: Result<Option<Finding>>) {
        match finding {
            Ok(Some(f)) => {
                self.counts[f.verdict as usize] += 1;
                let _ = writeln!(self.lines, "| {task} | {} | {} |", f.verdict, f.numbers);
            }
            Ok(None) => self.unmeasured.push(task.to_string()),
            Err(err) => {
                let _ = writeln!(self.lines, "| {task} | unreadable | {err:#} |");
            }
        }
    }

    /// A task whose numbers are there but cannot be set side by side, and why: it counts as
    /// not measured.
    fn refuse(&mut self, task: TaskId, why: &str) {
        self.unmeasured.push(task.to_string());
        let _ = writeln!(self.lines, "| {task} | not comparable | {why} |");
    }

    fn markdown(&self) -> String {
        let [does_not, noise, reproduces] = self.counts;
        let mut md = format!(
            "### {}\n\nReproduces on {reproduces}, within noise on {noise}, does not on \
             {does_not}",
            self.title
        );
        if !self.unmeasured.is_empty() {
            let _ = write!(md, "; not measured on {}", self.unmeasured.join(", "));
        }
        md.push_str(".\n\n");
        if !self.lines.is_empty() {
            md.push_str("| task | verdict | numbers |\n|---|---|---|\n");
            md.push_str(&self.lines);
            md.push('\n');
        }
        md
    }
}

/// The training depth of the grid's PTN and PPN runs.
pub const GRID_DEPTH: usize = 2;

/// The deeper training depths of Table 3, each a grid of its own in `table3/depth<d>/`.
const TABLE3_DEPTHS: [usize; 2] = [5, 10];

/// Why one task's Table 3 grids cannot stand side by side: `inits` names each grid's weight
/// inits (the d = 2 grid's PTN and PPN runs, then each deeper grid's rows of the task), and
/// they differ, or a deeper grid's `rows` do not say theirs (`dir` is that grid's folder).
/// The task is then refused as a whole, as its depths would compare inits, not depths; with
/// no deeper grid there is nothing to refuse.
fn incomparable(
    grid: &[String],
    deeper: &[(usize, std::path::PathBuf, Vec<&Row>)],
) -> Option<String> {
    if deeper.is_empty() {
        return None;
    }
    let mut inits: Vec<(usize, &str)> = grid.iter().map(|i| (GRID_DEPTH, i.as_str())).collect();
    for (d, dir, rows) in deeper {
        for row in rows {
            match row.weight_init() {
                Some(init) => inits.push((*d, init)),
                None => {
                    return Some(format!(
                        "{} says no weight_init (rebuild it with `ptn reproduce --report-only \
                         --out {}`)",
                        row.file,
                        dir.display()
                    ));
                }
            }
        }
    }
    (crate::distinct(inits.iter().map(|(_, i)| *i)).len() > 1).then(|| {
        let listed: Vec<String> = crate::distinct(inits.into_iter())
            .iter()
            .map(|(d, i)| format!("d = {d} {i}"))
            .collect();
        format!(
            "its grids start from different weight inits: {}",
            listed.join(", ")
        )
    })
}

/// How a planning table's models stand to the grid's runs of their task.
enum Provenance {
    /// The same weight init.
    Same,
    /// The table does not say (written before its `weight_init` column existed).
    Unrecorded,
    /// Another init: why the table's numbers are not this grid's.
    Other(String),
}

impl Provenance {
    /// `finding`, its numbers marked when the table does not say its models' init.
    fn note(&self, finding: Result<Option<Finding>>) -> Result<Option<Finding>> {
        let mut finding = finding?;
        if let (Provenance::Unrecorded, Some(f)) = (self, &mut finding) {
            f.numbers
                .push_str(" (the table does not say its models' init)");
        }
        Ok(finding)
    }
}

/// The provenance of a planning table's `rows` against `grid`, the inits of the grid's PTN
/// and PPN runs of the task.
fn init_of(rows: &Result<Option<Vec<Row>>>, grid: &[String]) -> Provenance {
    let Ok(Some(rows)) = rows else {
        return Provenance::Same;
    };
    let Some(inits) = rows
        .iter()
        .map(Row::weight_init)
        .collect::<Option<Vec<_>>>()
    else {
        return Provenance::Unrecorded;
    };
    match inits.iter().find(|init| !grid.iter().any(|g| g == *init)) {
        Some(other) => Provenance::Other(format!(
            "{} is of models from weight_init {other}, the grid's runs start from {}",
            rows[0].file,
            grid.join(" and ")
        )),
        None => Provenance::Same,
    }
}

/// The folder of Table 3's grid at training depth `d`.
fn depth_dir(tables: &Path, d: usize) -> std::path::PathBuf {
    tables.join("table3").join(format!("depth{d}"))
}

/// The report's claims section for `tasks`: Figure 5 and the Table 2 magnitude from the grid
/// (`returns(task, algo)` gives each seed's returns), Tables 1 and 2 from
/// `tables/table1/<task>/table1.csv` and `tables/table2/<task>/table2.csv`, Table 3 from the
/// grid and the `results.csv` of `tables/table3/depth<d>/` for d = 5, 10, when all start from
/// one weight init (`grid_inits(task)`: the inits of the grid's PTN and PPN runs of `task`).
pub fn report(
    tables: &Path,
    tasks: &[TaskId],
    grid_inits: impl Fn(TaskId) -> Vec<String>,
    returns: impl Fn(TaskId, Algo) -> Vec<SeedReturns>,
) -> String {
    let deeper: Vec<(usize, Result<Option<Vec<Row>>>)> = TABLE3_DEPTHS
        .iter()
        .map(|&d| (d, read_csv(&depth_dir(tables, d).join("results.csv"))))
        .collect();
    let mut fig5 = Section::new("PTN ≥ PPN ≥ PPO in training return (Figure 5)");
    let mut magnitude = Section::new("PTN π-Q d2 b5 reaches the paper's Table 2 figure");
    let mut more_branches = Section::new("π-Q with b = 5 beats b = 1 (Table 2)");
    let mut q_falls = Section::new("Q-backup falls from b = 1 to b = 5 (Table 2)");
    let mut correlation = Section::new("π correlates with Q⁰ at the paper's magnitude (Table 1)");
    let mut depth =
        Section::new("β keeps PTN steadier than PPN across training depths 2, 5 and 10 (Table 3)");
    for &task in tasks {
        let train = |algo| -> Vec<f64> { returns(task, algo).iter().map(|r| r.train).collect() };
        let (ptn, ppn, ppo) = (train(Algo::Ptn), train(Algo::Ppn), train(Algo::Ppo));
        let all = !ptn.is_empty() && !ppn.is_empty() && !ppo.is_empty();
        fig5.add(task, Ok(all.then(|| figure5(&ptn, &ppn, &ppo))));
        let tree: Vec<f64> = returns(task, Algo::Ptn)
            .iter()
            .filter_map(|r| r.tree)
            .collect();
        magnitude.add(
            task,
            Ok((!tree.is_empty()).then(|| table2_magnitude(task, &tree))),
        );
        let file = |table: &str| {
            tables
                .join(table)
                .join(task.to_string())
                .join(format!("{table}.csv"))
        };
        let inits = grid_inits(task);
        if inits.is_empty() {
            // No PTN or PPN runs of the task: no planning table is of this grid's models, and
            // Table 3 has nothing of this grid's to set beside the deeper grids.
            for section in [
                &mut more_branches,
                &mut q_falls,
                &mut correlation,
                &mut depth,
            ] {
                section.add(task, Ok(None));
            }
            continue;
        }
        let table2_rows = read_csv(&file("table2"));
        match init_of(&table2_rows, &inits) {
            Provenance::Other(why) => {
                more_branches.refuse(task, &why);
                q_falls.refuse(task, &why);
            }
            provenance => {
                let (b, q) = match table2_rows.and_then(|rows| rows.map(|r| table2(&r)).transpose())
                {
                    Ok(Some((b, q))) => (Ok(Some(b)), Ok(Some(q))),
                    Ok(None) => (Ok(None), Ok(None)),
                    Err(err) => (Err(anyhow::anyhow!("{err:#}")), Err(err)),
                };
                more_branches.add(task, provenance.note(b));
                q_falls.add(task, provenance.note(q));
            }
        }
        let table1_rows = read_csv(&file("table1"));
        match init_of(&table1_rows, &inits) {
            Provenance::Other(why) => correlation.refuse(task, &why),
            provenance => correlation.add(
                task,
                provenance
                    .note(table1_rows.and_then(|rows| rows.map(|r| table1(task, &r)).transpose())),
            ),
        }
        let model_free =
            |algo| -> Vec<f64> { returns(task, algo).iter().map(|r| r.model_free).collect() };
        let mut depths = vec![(GRID_DEPTH, model_free(Algo::Ptn), model_free(Algo::Ppn))];
        let mut unreadable = None;
        let mut compared = Vec::new();
        let name = task.to_string();
        for (d, rows) in &deeper {
            match rows {
                Ok(Some(rows)) => {
                    let here: Vec<&Row> = rows
                        .iter()
                        .filter(|r| r.get("task") == Some(&name))
                        .collect();
                    if here.is_empty() {
                        continue;
                    }
                    let cell = |algo: &str| -> Result<Vec<f64>> {
                        here.iter()
                            .filter(|r| r.get("algo") == Some(algo))
                            .map(|r| r.number("model_free_return"))
                            .collect()
                    };
                    match cell("ptn").and_then(|ptn| Ok((ptn, cell("ppn")?))) {
                        Ok((ptn, ppn)) => depths.push((*d, ptn, ppn)),
                        Err(err) => unreadable = Some(err),
                    }
                    compared.push((*d, depth_dir(tables, *d), here));
                }
                Ok(None) => {}
                Err(err) => unreadable = Some(anyhow::anyhow!("{err:#}")),
            }
        }
        match (unreadable, incomparable(&inits, &compared)) {
            (Some(err), _) => depth.add(task, Err(err)),
            (None, Some(why)) => depth.refuse(task, &why),
            (None, None) => depth.add(task, Ok(depth_stability(&depths))),
        }
    }
    let mut md = format!(
        "A claimed difference within twice its standard error (over seeds, models or states) is \
         *within noise*; Tables 1, 2 and 3 are read from `{}`.\n\n",
        tables.display()
    );
    for section in [fig5, magnitude, more_branches, q_falls, correlation, depth] {
        md.push_str(&section.markdown());
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_difference_counts_only_beyond_twice_its_standard_error() {
        assert_eq!(ordered(10.0, 4.0), Verdict::Reproduces);
        assert_eq!(ordered(8.0, 4.0), Verdict::WithinNoise);
        assert_eq!(ordered(-8.0, 4.0), Verdict::WithinNoise);
        assert_eq!(ordered(-10.0, 4.0), Verdict::DoesNot);
        assert_eq!(ordered(0.0, 0.0), Verdict::WithinNoise);
        // One seed: no noise estimate, nothing beyond it.
        assert_eq!(mean_se(&[3.0]).1, f64::INFINITY);
        let (mean, se) = mean_se(&[1.0, 2.0, 3.0]);
        assert_eq!(mean, 2.0);
        assert!((se - (1.0f64 / 3.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn a_setting_moves_the_return_only_beyond_the_combined_noise() {
        // Means 20 and 10, each with a standard error of 1/√3: 10 ± √(2/3).
        let (shift, numbers) = against_baseline(&[19.0, 20.0, 21.0], &[9.0, 10.0, 11.0]);
        assert_eq!((shift, numbers.as_str()), (Shift::Higher, "+10.0 ± 0.8"));
        assert_eq!(
            against_baseline(&[9.0, 10.0, 11.0], &[19.0, 20.0, 21.0]).0,
            Shift::Lower
        );
        // The same gap with a spread ten times as wide is within noise.
        let wide = against_baseline(&[10.0, 20.0, 30.0], &[0.0, 10.0, 20.0]);
        assert_eq!(wide, (Shift::WithinNoise, "+10.0 ± 8.2".to_owned()));
        // One seed on either side: no noise estimate, so nothing beyond it.
        assert_eq!(
            against_baseline(&[500.0], &[1.0, 2.0]),
            (
                Shift::WithinNoise,
                "+498.5 (one seed: no error known)".to_owned()
            )
        );
    }

    #[test]
    fn figure5_takes_the_weaker_of_its_two_comparisons() {
        let clear = figure5(
            &[300.0, 310.0, 320.0],
            &[200.0, 210.0, 220.0],
            &[0.0, 10.0, 20.0],
        );
        assert_eq!(clear.verdict, Verdict::Reproduces, "{}", clear.numbers);
        assert!(
            clear.numbers.contains("PTN − PPN +100.0"),
            "{}",
            clear.numbers
        );
        let tied = figure5(
            &[205.0, 215.0, 225.0],
            &[200.0, 210.0, 220.0],
            &[0.0, 10.0, 20.0],
        );
        assert_eq!(tied.verdict, Verdict::WithinNoise);
        let reversed = figure5(&[0.0, 10.0, 20.0], &[200.0, 210.0, 220.0], &[0.0, 1.0, 2.0]);
        assert_eq!(reversed.verdict, Verdict::DoesNot);
    }

    fn rows(csv: &str) -> Vec<Row> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        fs::write(&path, csv).unwrap();
        read_csv(&path).unwrap().unwrap()
    }

    #[test]
    fn table2_pairs_the_cells_model_by_model() {
        let csv = "task,backup,branches,model_means\n\
                   Ant-v4,PiQ,1,1000;2000;3000\n\
                   Ant-v4,PiQ,5,1100;2120;3090\n\
                   Ant-v4,Q,1,1000;2000;3000\n\
                   Ant-v4,Q,5,1010;1990;3000\n";
        let (branches, q) = table2(&rows(csv)).unwrap();
        // Unpaired, the models' spread (1000) would hide a +103 gain; paired it stands out.
        assert_eq!(
            branches.verdict,
            Verdict::Reproduces,
            "{}",
            branches.numbers
        );
        assert!(branches.numbers.contains("+103.3"), "{}", branches.numbers);
        assert_eq!(q.verdict, Verdict::WithinNoise, "{}", q.numbers);
        let missing = table2(&rows(
            "task,backup,branches,model_means\nAnt-v4,PiQ,1,1;2\n",
        ));
        assert!(
            missing.unwrap_err().to_string().contains("PiQ b = 5"),
            "a missing cell is named"
        );
        let uneven = "task,backup,branches,model_means\n\
                      Ant-v4,PiQ,1,1;2\nAnt-v4,PiQ,5,1\nAnt-v4,Q,1,1\nAnt-v4,Q,5,1\n";
        assert!(table2(&rows(uneven)).is_err());
    }

    #[test]
    fn table1_reads_the_literal_reading_and_lists_the_others() {
        let csv = |pi: f64| {
            format!(
                "task,states,reading,mean,variance\n\
                 Hopper-v4,10000,pearson_pi,{pi},0.1\n\
                 Hopper-v4,10000,pearson_log_pi,0.95,0.1\n\
                 Hopper-v4,10000,spearman,0.9,0.1\n"
            )
        };
        let far = table1(TaskId::Hopper, &rows(&csv(0.3))).unwrap();
        assert_eq!(far.verdict, Verdict::DoesNot, "{}", far.numbers);
        assert!(far.numbers.contains("log π 0.950"), "{}", far.numbers);
        let near = table1(TaskId::Hopper, &rows(&csv(0.9))).unwrap(); // paper 0.937
        assert_eq!(near.verdict, Verdict::Reproduces);
        let bad = table1(TaskId::Hopper, &rows(&csv(0.3).replace(",0.3,", ",x,")));
        assert!(bad.unwrap_err().to_string().contains("mean \"x\""));
        // A table over no states has no correlation to judge (its mean 0 is no reading).
        let empty = table1(
            TaskId::Hopper,
            &rows(&csv(0.0).replace("10000,pearson_pi,", "0,pearson_pi,")),
        );
        assert!(
            empty
                .unwrap_err()
                .to_string()
                .contains("averages over 0 states"),
            "a table of no states is refused"
        );
        // The π-Q reading is listed where the table has it, and read like the others.
        assert!(!far.numbers.contains("π-Q"), "{}", far.numbers);
        let piq = csv(0.3) + "Hopper-v4,10000,pearson_pi_piq,0.936,0.0\n";
        let listed = table1(TaskId::Hopper, &rows(&piq)).unwrap();
        assert_eq!(listed.verdict, Verdict::DoesNot, "{}", listed.numbers);
        assert!(
            listed.numbers.contains("π against π-Q's Q⁰ 0.936"),
            "{}",
            listed.numbers
        );
        let bad = table1(TaskId::Hopper, &rows(&piq.replace(",0.936,", ",y,")));
        assert!(bad.unwrap_err().to_string().contains("mean \"y\""));
        let control = piq + "Hopper-v4,10000,pearson_pi_sqrt_pi,0.94,0.0\n";
        let listed = table1(TaskId::Hopper, &rows(&control)).unwrap();
        assert!(
            listed
                .numbers
                .contains("π-Q's Q⁰ 0.936, π against √π 0.940"),
            "{}",
            listed.numbers
        );
    }

    #[test]
    fn the_report_counts_verdicts_and_names_what_is_not_measured() {
        let tables = tempfile::tempdir().unwrap();
        let dir = tables.path().join("table2").join("Ant-v4");
        fs::create_dir_all(&dir).unwrap();
        fs::write(
            dir.join("table2.csv"),
            "task,backup,branches,model_means\nAnt-v4,PiQ,1,1;2;3\nAnt-v4,PiQ,5,11;12;13\n\
             Ant-v4,Q,1,1;2;3\nAnt-v4,Q,5,1;2;3\n",
        )
        .unwrap();
        let depth5 = tables.path().join("table3").join("depth5");
        fs::create_dir_all(&depth5).unwrap();
        fs::write(
            depth5.join("results.csv"),
            "task,algo,seed,model_free_return,weight_init\nAnt-v4,ptn,0,29,pytorch\n\
             Ant-v4,ptn,1,31,pytorch\nAnt-v4,ppn,0,1000,pytorch\nAnt-v4,ppn,1,1010,pytorch\n",
        )
        .unwrap();
        let seed = |train, tree| SeedReturns {
            train,
            model_free: train,
            tree,
        };
        let md = report(
            tables.path(),
            &[TaskId::Ant, TaskId::Hopper],
            |_| vec!["pytorch".into()],
            |task, algo| match (task, algo) {
                (TaskId::Ant, Algo::Ptn) => {
                    vec![seed(30.0, Some(2400.0)), seed(31.0, Some(2300.0))]
                }
                (TaskId::Ant, _) => vec![seed(10.0, None), seed(11.0, None)],
                _ => vec![],
            },
        );
        assert!(
            md.contains("### π-Q with b = 5 beats b = 1 (Table 2)\n\nReproduces on 1, within noise on 0, does not on 0; not measured on Hopper-v4."),
            "{md}"
        );
        assert!(
            md.contains("| Ant-v4 | reproduces | ours 2350.0, paper 2370.0 ± 371.3 |"),
            "{md}"
        );
        assert!(
            md.contains("| Ant-v4 | within noise | PTN 30.5, PPN 10.5"),
            "{md}"
        );
        assert!(
            md.contains("not measured on Ant-v4, Hopper-v4"),
            "Table 1: {md}"
        );
        // PTN 30.5 at d = 2 and 30 at d = 5; PPN 10.5 and 1005.
        assert!(
            md.contains("| Ant-v4 | reproduces | d = 2: PTN 30.5, PPN 10.5; d = 5: PTN 30.0, PPN 1005.0; spread PTN 0.5, PPN 994.5"),
            "Table 3: {md}"
        );
    }

    #[test]
    fn a_planning_table_of_another_init_is_not_this_grids() {
        let tables = tempfile::tempdir().unwrap();
        let dir = tables.path().join("table2").join("Ant-v4");
        fs::create_dir_all(&dir).unwrap();
        let table2 = |init: Option<&str>| {
            let (head, cell) = match init {
                Some(init) => (",weight_init", format!(",{init}")),
                None => ("", String::new()),
            };
            let rows: String = [
                ("PiQ", 1, "1;2;3"),
                ("PiQ", 5, "11;12;13"),
                ("Q", 1, "1;2;3"),
            ]
            .iter()
            .chain(&[("Q", 5, "1;2;3")])
            .map(|(b, n, means)| format!("Ant-v4,{b},{n},{means}{cell}\n"))
            .collect();
            fs::write(
                dir.join("table2.csv"),
                format!("task,backup,branches,model_means{head}\n{rows}"),
            )
            .unwrap();
            report(
                tables.path(),
                &[TaskId::Ant],
                |_| vec!["pytorch".into()],
                |_, _| vec![],
            )
        };
        let md = table2(Some("kaiming-relu"));
        assert!(
            md.contains("| Ant-v4 | not comparable | ")
                && md.contains(
                    "is of models from weight_init kaiming-relu, the grid's runs start from pytorch"
                ),
            "{md}"
        );
        assert!(
            md.contains("beats b = 1 (Table 2)\n\nReproduces on 0, within noise on 0, does not on 0; not measured on Ant-v4."),
            "{md}"
        );
        let md = table2(Some("pytorch"));
        assert!(
            md.contains("| Ant-v4 | reproduces | b5 − b1 +10.0") && !md.contains("not comparable"),
            "{md}"
        );
        let md = table2(None);
        assert!(
            md.contains("over 3 models (the table does not say its models' init) |"),
            "{md}"
        );
        // A grid of PPO alone has no models a planning table could be of, nor runs for
        // Table 3 to set beside a deeper grid's.
        for depth in ["depth5", "depth10"] {
            let dir = tables.path().join("table3").join(depth);
            fs::create_dir_all(&dir).unwrap();
            fs::write(
                dir.join("results.csv"),
                "task,algo,seed,model_free_return,weight_init\nAnt-v4,ptn,0,29,pytorch\n\
                 Ant-v4,ppn,0,1000,pytorch\n",
            )
            .unwrap();
        }
        let md = report(tables.path(), &[TaskId::Ant], |_| vec![], |_, _| vec![]);
        for claim in ["beats b = 1 (Table 2)", "depths 2, 5 and 10 (Table 3)"] {
            assert!(
                md.contains(&format!("{claim}\n\nReproduces on 0, within noise on 0, does not on 0; not measured on Ant-v4.")),
                "{claim}: {md}"
            );
        }
    }

    #[test]
    fn a_deeper_grid_from_another_init_is_not_set_beside_the_grid() {
        let tables = tempfile::tempdir().unwrap();
        let depth5 = tables.path().join("table3").join("depth5");
        fs::create_dir_all(&depth5).unwrap();
        let returns = |_, _| {
            let seed = |x| SeedReturns {
                train: x,
                model_free: x,
                tree: None,
            };
            vec![seed(30.0), seed(31.0)]
        };
        let table3 = |csv: &str, grid: &[&str]| {
            fs::write(depth5.join("results.csv"), csv).unwrap();
            let grid: Vec<String> = grid.iter().map(|i| i.to_string()).collect();
            let md = report(tables.path(), &[TaskId::Ant], |_| grid.clone(), returns);
            // Table 3's section comes last.
            let line = md
                .lines()
                .rfind(|l| l.starts_with("| Ant-v4 |"))
                .map(str::to_owned);
            (md, line)
        };
        let rows = "task,algo,seed,model_free_return,weight_init\n\
                    Ant-v4,ptn,0,29,kaiming-relu\nAnt-v4,ppn,0,1000,kaiming-relu\n";
        let (md, line) = table3(rows, &["pytorch"]);
        let line = line.unwrap_or_else(|| panic!("no Table 3 line: {md}"));
        assert!(
            line.contains("| not comparable |")
                && line.contains("different weight inits: d = 2 pytorch, d = 5 kaiming-relu"),
            "{line}"
        );
        assert!(
            md.contains("across training depths 2, 5 and 10 (Table 3)\n\nReproduces on 0, within noise on 0, does not on 0; not measured on Ant-v4."),
            "{md}"
        );
        // The same init compares; a grid of mixed inits, or an older results.csv without the
        // column, does not.
        let (md, line) = table3(rows, &["kaiming-relu"]);
        assert!(line.is_some_and(|l| l.contains("d = 5: PTN 29.0")), "{md}");
        let (md, line) = table3(rows, &["kaiming-relu", "pytorch"]);
        assert!(
            line.is_some_and(|l| l.contains("d = 2 kaiming-relu, d = 2 pytorch")),
            "{md}"
        );
        let (md, line) = table3(
            "task,algo,seed,model_free_return\nAnt-v4,ptn,0,29\nAnt-v4,ppn,0,1000\n",
            &["pytorch"],
        );
        let hint = format!("--report-only --out {}", depth5.display());
        assert!(
            line.is_some_and(|l| l.contains("says no weight_init") && l.contains(&hint)),
            "{md}"
        );
        // A deeper grid without rows of this task leaves it as the d = 2 grid has it.
        let (md, _) = table3(
            "task,algo,seed,model_free_return\nHopper-v4,ptn,0,29\n",
            &["kaiming-relu", "pytorch"],
        );
        assert!(
            !md.contains("not comparable") && md.contains("(Table 3)\n\nReproduces on 0, within noise on 0, does not on 0; not measured on Ant-v4."),
            "{md}"
        );
    }

    #[test]
    fn depth_stability_compares_the_spreads_over_depths() {
        let steady = |x: f64| vec![x - 1.0, x, x + 1.0];
        let ptn_steady = [
            (2, steady(100.0), steady(100.0)),
            (5, steady(102.0), steady(60.0)),
            (10, steady(98.0), steady(80.0)),
        ];
        let f = depth_stability(&ptn_steady).unwrap();
        assert_eq!(f.verdict, Verdict::Reproduces, "{}", f.numbers);
        assert!(
            f.numbers.contains("spread PTN 4.0, PPN 40.0"),
            "{}",
            f.numbers
        );
        let ppn_steady = [
            (2, steady(100.0), steady(50.0)),
            (5, steady(60.0), steady(51.0)),
        ];
        assert_eq!(
            depth_stability(&ppn_steady).unwrap().verdict,
            Verdict::DoesNot
        );
        // One depth, or a depth with one algorithm missing, is no comparison.
        assert!(depth_stability(&ptn_steady[..1]).is_none());
        assert!(depth_stability(&[ptn_steady[0].clone(), (5, vec![], steady(1.0))]).is_none());
    }
}
