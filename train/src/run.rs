//! A run's folder: the resolved config, scalar logs as CSV (one row per iteration, one per
//! episode) and as TensorBoard events, the learning-curve PNG, and checkpoints.
//!
//! ```text
//! runs/Hopper-v4-ptn-d2-s0-2026-12-12T05-30-00Z/
//!   config.toml      progress.csv     episodes.csv     evaluations.csv     curve.png
//!   events.out.tfevents.1781241000.ptn
//!   checkpoints/checkpoint-000010.safetensors  checkpoints/latest
//! ```

use std::fs::{self, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail, ensure};

use crate::plot::{self, Series};
use crate::report::{Evaluation, IterationReport};
use crate::tensorboard;
use ptn_model::checkpoint::{self, Contents};
use ptn_model::config::{Algo, Config};

/// A named line of (x, y) points.
pub type Curve = (String, Vec<(f64, f64)>);

const EVALUATIONS_HEADER: &str = "iteration,global_step,policy,episodes,mean_return,std_return\n";
const EPISODES_HEADER: &str = "global_step,env,return,length,truncated\n";

/// `progress.csv`'s header: a column for every loss term of `cfg`'s algorithm and depth.
fn progress_header(cfg: &Config) -> String {
    let (p, v, r) = loss_columns(cfg);
    let mut header: Vec<String> = [
        "iteration",
        "global_step",
        "wall_seconds",
        "sps",
        "episodes",
        "recent_return",
        "learning_rate",
        "loss",
    ]
    .map(String::from)
    .to_vec();
    header.extend((0..p).map(|i| format!("policy_loss_{i}")));
    header.extend((0..v).map(|i| format!("value_loss_{i}")));
    header.extend((0..r).map(|i| format!("reward_loss_{i}")));
    header.extend(
        [
            "entropy",
            "approx_kl",
            "clip_fraction",
            "explained_variance",
            "grad_norm",
            "reward_scale",
            "collect_seconds",
            "update_seconds",
        ]
        .map(String::from),
    );
    header.join(",") + "\n"
}

/// Checkpoints kept besides the newest.
const KEEP_CHECKPOINTS: usize = 3;

#[derive(Clone, Debug)]
pub struct RunDir {
    path: PathBuf,
    /// The folder's lock, for a trainer that writes it (see [`RunDir::held`]).
    held: Option<Arc<fs::File>>,
}

/// Refuses a `path` that is a file where a folder `purpose` is wanted, before the OS's
/// "File exists" or "Not a directory" would say it less plainly.
fn refuse_a_file(path: &Path, purpose: &str) -> Result<()> {
    if path.exists() && !path.is_dir() {
        bail!("{} is a file; give a folder {purpose}", path.display());
    }
    Ok(())
}

/// Takes the advisory lock on the run folder at `path`, or says that another process holds
/// it. The system drops the lock with its process, so a crashed run never stays locked.
fn hold(path: &Path) -> Result<Arc<fs::File>> {
    let folder = fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    match folder.try_lock() {
        Ok(()) => Ok(Arc::new(folder)),
        Err(fs::TryLockError::WouldBlock) => bail!(
            "{} is in use: another process is training this run",
            path.display()
        ),
        Err(fs::TryLockError::Error(err)) => {
            Err(err).with_context(|| format!("locking {}", path.display()))
        }
    }
}

/// How many per-depth loss columns each algorithm logs: (policy, value, reward).
fn loss_columns(cfg: &Config) -> (usize, usize, usize) {
    match cfg.algo {
        Algo::Ppo => (1, 1, 0),
        Algo::Ptn => (cfg.depth, cfg.depth, cfg.depth),
        Algo::Ppn => (cfg.depth, cfg.depth + 1, cfg.depth),
    }
}

impl RunDir {
    /// A new run folder under `root`, named after the task, algorithm, depth, seed and time.
    pub fn create_under(root: &Path, cfg: &Config) -> Result<RunDir> {
        let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
            .to_string()
            .replace(':', "-");
        let depth = if cfg.algo == Algo::Ppo {
            String::new()
        } else {
            format!("-d{}", cfg.depth)
        };
        let name = format!("{}-{}{depth}-s{}-{stamp}", cfg.env, cfg.algo, cfg.seed);
        refuse_a_file(root, "to hold new runs (--runs)")?;
        fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
        // Runs started in the same second (a sweep launched in a loop) each get a folder of
        // their own: creating one is atomic, and a taken name gets a suffix.
        for attempt in 1.. {
            let path = match attempt {
                1 => root.join(&name),
                n => root.join(format!("{name}-{n}")),
            };
            match fs::create_dir(&path) {
                Ok(()) => return RunDir::create(&path),
                Err(err) if err.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(err) => {
                    return Err(err).with_context(|| format!("creating {}", path.display()));
                }
            }
        }
        unreachable!("the attempts never end")
    }

    /// A new run folder at `path`; refuses one that already holds a run.
    pub fn create(path: &Path) -> Result<RunDir> {
        refuse_a_file(path, "for the run (--run-dir)")?;
        if path.join("config.toml").exists() {
            if !RunDir::has_checkpoint(path) {
                RunDir::made_by_a_run(path)?;
                bail!(
                    "{} already holds a run that stopped before its first checkpoint; \
                     use --resume-if-exists to start it over, or another folder",
                    path.display()
                );
            }
            bail!(
                "{} already holds a run; use --resume to continue it",
                path.display()
            );
        }
        let run = RunDir {
            path: path.to_owned(),
            held: None,
        };
        if let Some(file) = run.files_of_a_run()?.first() {
            bail!(
                "{} already holds {}, which a new run would overwrite; give --run-dir an empty \
                 or new folder",
                path.display(),
                file.display()
            );
        }
        fs::create_dir_all(path.join("checkpoints"))
            .with_context(|| format!("creating {}", path.display()))?;
        Ok(run)
    }

    /// The files of this folder that a run writes (the checkpoints folder counts only when
    /// it holds something).
    fn files_of_a_run(&self) -> Result<Vec<PathBuf>> {
        let mut found: Vec<PathBuf> = self
            .logs()
            .into_iter()
            .filter(|file| file.exists())
            .collect();
        let checkpoints = self.path.join("checkpoints");
        if fs::read_dir(&checkpoints).is_ok_and(|mut entries| entries.next().is_some()) {
            found.push(checkpoints);
        }
        found.extend(tensorboard::files(&self.path)?);
        Ok(found)
    }

    /// This folder, locked for one trainer: a second process that would write the same run
    /// (started into the same folder, or resuming a run still training) is refused.
    pub fn held(mut self) -> Result<RunDir> {
        if self.held.is_none() {
            self.held = Some(hold(&self.path)?);
        }
        Ok(self)
    }

    /// Whether the run folder at `path` has a checkpoint to resume from.
    pub fn has_checkpoint(path: &Path) -> bool {
        path.join(checkpoint::LATEST).is_file()
    }

    /// Refuses a folder with a `config.toml` that a run did not make: a run makes its
    /// `checkpoints` folder and saves its whole configuration there, and a folder without
    /// both may hold a user's own files under a run's names, which are not to be replaced.
    fn made_by_a_run(path: &Path) -> Result<()> {
        let config = path.join("config.toml");
        let refusal = |why: String| {
            anyhow::anyhow!(
                "{} is no run's folder ({why}); nothing in it is changed: give --run-dir an \
                 empty or new folder",
                path.display()
            )
        };
        if !path.join("checkpoints").is_dir() {
            return Err(refusal(format!(
                "it holds {} but no checkpoints folder",
                config.display()
            )));
        }
        Config::load_saved(&config, &[]).map_err(|e| {
            refusal(format!(
                "{} is no run's configuration: {e:#}",
                config.display()
            ))
        })?;
        Ok(())
    }

    /// Empties a run folder whose run stopped before its first checkpoint (killed, or failed
    /// to start), so that the run can start there again: its config and logs describe
    /// nothing that can be resumed. Refuses a folder with a checkpoint, and one no run made.
    pub fn clear_unstarted(path: &Path) -> Result<()> {
        if RunDir::has_checkpoint(path) {
            bail!("{} has a checkpoint; resume it instead", path.display());
        }
        RunDir::made_by_a_run(path)?;
        let run = RunDir {
            path: path.to_owned(),
            held: Some(hold(path)?),
        };
        // A run killed while writing its first checkpoint leaves the file without `latest`
        // (kept: it is training to resume by hand) or a temporary file (removed).
        let checkpoints = path.join("checkpoints");
        let mut temporary = Vec::new();
        for entry in fs::read_dir(&checkpoints).into_iter().flatten() {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.contains(".tmp-") {
                temporary.push(entry.path());
            } else {
                bail!(
                    "{} holds {name} but no checkpoints/latest: write that file's name into \
                     checkpoints/latest to resume it, or delete the folder to start over",
                    checkpoints.display()
                );
            }
        }
        let events = tensorboard::files(path)?;
        for file in run
            .logs()
            .into_iter()
            .chain([run.config_path(), tensorboard::rewrite_file(path)])
            .chain(events)
            .chain(temporary)
        {
            match fs::remove_file(&file) {
                Err(err) if err.kind() != std::io::ErrorKind::NotFound => {
                    return Err(err).with_context(|| format!("removing {}", file.display()));
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// An existing run folder, to resume.
    pub fn open(path: &Path) -> Result<RunDir> {
        if !path.join("config.toml").is_file() {
            bail!("{} is not a run folder (no config.toml)", path.display());
        }
        Ok(RunDir {
            path: path.to_owned(),
            held: None,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The logs a run writes as it trains (its events files aside).
    fn logs(&self) -> [PathBuf; 4] {
        [
            self.progress_path(),
            self.episodes_path(),
            self.evaluations_path(),
            self.curve_path(),
        ]
    }

    pub fn config_path(&self) -> PathBuf {
        self.path.join("config.toml")
    }

    /// The settings a resume of this run trains with, `overrides` over them: `config.toml`,
    /// where a setting the file lacks is the latest checkpoint's (see
    /// [`Config::load_for_resume`]), refused as the resume would refuse them. A run without a
    /// checkpoint to resume from (none yet, or a `checkpoints/latest` that lost it, which the
    /// resume itself reports) reads as saved.
    pub fn resumed_config(&self, overrides: &[String]) -> Result<Config> {
        if self.latest_checkpoint().is_err() {
            return Config::load_saved(&self.config_path(), overrides);
        }
        Ok(crate::trainer::resumption(self, overrides)?.cfg)
    }

    fn progress_path(&self) -> PathBuf {
        self.path.join("progress.csv")
    }

    fn episodes_path(&self) -> PathBuf {
        self.path.join("episodes.csv")
    }

    fn evaluations_path(&self) -> PathBuf {
        self.path.join("evaluations.csv")
    }

    pub fn curve_path(&self) -> PathBuf {
        self.path.join("curve.png")
    }

    /// Writes the config and the logs' headers.
    pub(crate) fn start(&self, cfg: &Config) -> Result<()> {
        self.save_config(cfg)?;
        for (path, header) in [
            (self.progress_path(), progress_header(cfg)),
            (self.episodes_path(), EPISODES_HEADER.to_owned()),
            (self.evaluations_path(), EVALUATIONS_HEADER.to_owned()),
        ] {
            fs::write(&path, header).with_context(|| format!("writing {}", path.display()))?;
        }
        tensorboard::create(&self.path)?;
        Ok(())
    }

    /// Appends one evaluation's rows (one per test policy).
    pub(crate) fn log_evaluations(&self, iteration: u64, evaluations: &[Evaluation]) -> Result<()> {
        let rows: String = evaluations
            .iter()
            .map(|e| {
                format!(
                    "{iteration},{},{},{},{},{}\n",
                    e.global_step, e.policy, e.episodes, e.mean, e.std
                )
            })
            .collect();
        append(&self.evaluations_path(), &rows)?;
        for e in evaluations {
            tensorboard::append_scalars(
                &self.path,
                e.global_step,
                &evaluation_scalars(e.policy, e.mean, e.std),
            )?;
        }
        Ok(())
    }

    /// (policy, points of (global step, mean return)) from `evaluations.csv`, in first-seen order.
    pub fn evaluation_curves(&self) -> Result<Vec<Curve>> {
        let text = fs::read_to_string(self.evaluations_path()).unwrap_or_default();
        let mut curves: Vec<Curve> = Vec::new();
        for (step, policy, mean, _) in evaluation_rows(&text) {
            let point = (step as f64, mean);
            match curves.iter_mut().find(|(p, _)| p == policy) {
                Some((_, points)) => points.push(point),
                None => curves.push((policy.to_string(), vec![point])),
            }
        }
        Ok(curves)
    }

    pub(crate) fn save_config(&self, cfg: &Config) -> Result<()> {
        let text = format!("# Resolved configuration of this run.\n{}", cfg.to_toml());
        fs::write(self.config_path(), text)
            .with_context(|| format!("writing {}", self.config_path().display()))
    }

    /// Appends the iteration's row and its finished episodes.
    pub(crate) fn log_iteration(&self, r: &IterationReport) -> Result<()> {
        let recent = r.recent_return.map(|x| x.to_string()).unwrap_or_default();
        let mut row = vec![
            r.iteration.to_string(),
            r.global_step.to_string(),
            format!("{:.3}", r.wall_seconds),
            format!("{:.1}", r.sps),
            r.episodes.len().to_string(),
            recent,
            r.learning_rate.to_string(),
            r.loss.total.to_string(),
        ];
        let mut header = String::new();
        fs::File::open(self.progress_path())
            .and_then(|file| BufReader::new(file).read_line(&mut header))
            .with_context(|| format!("reading {}", self.progress_path().display()))?;
        let terms = [
            (&r.loss.policy, "policy_loss_"),
            (&r.loss.value, "value_loss_"),
            (&r.loss.reward, "reward_loss_"),
        ];
        for (values, prefix) in terms {
            let width = header.split(',').filter(|c| c.starts_with(prefix)).count();
            ensure!(
                values.len() <= width,
                "{} {prefix}* terms for {width} columns",
                values.len()
            );
            // An iteration whose last epoch had every step skipped averaged no terms: NaN,
            // not fewer fields, which would shift every later column under another name.
            row.extend(values.iter().map(f64::to_string));
            row.extend(std::iter::repeat_n("NaN".to_owned(), width - values.len()));
        }
        row.extend(
            [
                r.loss.entropy,
                r.loss.approx_kl,
                r.loss.clip_fraction,
                r.explained_variance,
                r.grad_norm,
                r.reward_scale,
                r.collect_seconds,
                r.update_seconds,
            ]
            .map(|x| x.to_string()),
        );
        append(&self.progress_path(), &(row.join(",") + "\n"))?;
        tensorboard::append_scalars(&self.path, r.global_step, &progress_scalars(&header, &row))?;
        let episodes: String = r
            .episodes
            .iter()
            .map(|(step, e)| {
                format!(
                    "{step},{},{},{},{}\n",
                    e.env, e.total_reward, e.length, e.truncated
                )
            })
            .collect();
        append(&self.episodes_path(), &episodes)
    }

    /// Drops log rows written after the checkpoint a resumed run continues from.
    pub(crate) fn truncate_logs(
        &self,
        cfg: &Config,
        iteration: u64,
        global_step: u64,
    ) -> Result<()> {
        keep_rows(&self.progress_path(), &progress_header(cfg), |first| {
            first.parse::<u64>().is_ok_and(|i| i <= iteration)
        })?;
        keep_rows(&self.evaluations_path(), EVALUATIONS_HEADER, |first| {
            first.parse::<u64>().is_ok_and(|i| i <= iteration)
        })?;
        keep_rows(&self.episodes_path(), EPISODES_HEADER, |first| {
            first.parse::<u64>().is_ok_and(|s| s <= global_step)
        })?;
        self.rewrite_events()
    }

    /// Rebuilds the events file from the kept rows of `progress.csv` and `evaluations.csv`,
    /// so TensorBoard shows what the logs hold, whatever state a crash left the file in.
    fn rewrite_events(&self) -> Result<()> {
        let progress = fs::read_to_string(self.progress_path())?;
        let mut lines = progress.lines();
        let header = lines.next().unwrap_or_default();
        let mut records: Vec<(u64, Vec<(String, f64)>)> = lines
            .filter_map(|line| {
                let row: Vec<&str> = line.split(',').collect();
                let step = row.get(1)?.parse().ok()?;
                Some((step, progress_scalars(header, &row)))
            })
            .collect();
        let evaluations = fs::read_to_string(self.evaluations_path())?;
        records.extend(
            evaluation_rows(&evaluations)
                .map(|(step, policy, mean, std)| (step, evaluation_scalars(policy, mean, std))),
        );
        // Stable: at one step, the iteration's row comes before its evaluations.
        records.sort_by_key(|(step, _)| *step);
        tensorboard::rewrite(&self.path, &records)
    }

    /// Writes `checkpoints/checkpoint-NNNNNN.safetensors`, then points `checkpoints/latest`
    /// at it (both atomically) and prunes old checkpoints.
    pub(crate) fn write_checkpoint(&self, iteration: u64, contents: &Contents) -> Result<()> {
        let dir = self.path.join("checkpoints");
        let name = format!("checkpoint-{iteration:06}.safetensors");
        checkpoint::write_atomic(&dir.join(&name), contents)?;
        checkpoint::write_bytes_atomic(&dir.join("latest"), format!("{name}\n").as_bytes())?;
        let mut old = Vec::new();
        for entry in fs::read_dir(&dir).with_context(|| format!("reading {}", dir.display()))? {
            let path = entry?.path();
            let Some(file) = path.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            if file.starts_with('.') && file.contains(".tmp-") {
                // A write that a crash (or a full disk, before such files were removed) cut
                // off: this process's own are renamed by now, and the run is held by it.
                fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
            } else if file.starts_with("checkpoint-") && file != name {
                old.push(path);
            }
        }
        old.sort();
        while old.len() > KEEP_CHECKPOINTS {
            let path = old.remove(0);
            fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
        Ok(())
    }

    /// The checkpoint `checkpoints/latest` names.
    pub fn latest_checkpoint(&self) -> Result<PathBuf> {
        checkpoint::latest_in(&self.path)
    }

    /// The training loop's wall time over every session of the run, as its last logged
    /// iteration says (`progress.csv`'s `wall_seconds`, which a resumed run carries on).
    pub fn training_seconds(&self) -> Result<f64> {
        self.last_logged("wall_seconds")?
            .with_context(|| format!("{} logs no iteration", self.progress_path().display()))
    }

    /// Environment steps trained, as the last logged iteration says; 0 before the first.
    pub fn trained_steps(&self) -> Result<u64> {
        Ok(self.last_logged("global_step")?.unwrap_or(0.0) as u64)
    }

    /// `column` of `progress.csv`'s last readable row; `None` before the first iteration.
    fn last_logged(&self, column: &str) -> Result<Option<f64>> {
        let path = self.progress_path();
        let text =
            fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let mut lines = whole_lines(&text);
        let at = lines
            .next()
            .and_then(|header| header.split(',').position(|c| c == column))
            .with_context(|| format!("{} has no {column} column", path.display()))?;
        Ok(lines
            .filter_map(|line| line.split(',').nth(at)?.parse::<f64>().ok())
            .next_back())
    }

    /// Episode returns as (global step, return) from `episodes.csv`.
    pub fn episode_returns(&self) -> Result<Vec<(f64, f64)>> {
        let path = self.episodes_path();
        let text =
            fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        Ok(whole_lines(&text)
            .skip(1)
            .filter_map(|line| {
                let mut fields = line.split(',');
                let step = fields.next()?.parse().ok()?;
                let ret = fields.nth(1)?.parse().ok()?;
                Some((step, ret))
            })
            .collect())
    }

    /// Redraws `curve.png` from the episode log.
    pub(crate) fn plot_curve(&self, cfg: &Config) -> Result<()> {
        let returns = self.episode_returns()?;
        if returns.is_empty() {
            return Ok(());
        }
        let title = format!(
            "{} {} (seed {})",
            cfg.env,
            cfg.algo.to_string().to_uppercase(),
            cfg.seed
        );
        let mut series = vec![
            Series {
                label: "episode return".into(),
                points: returns.clone(),
                faint: true,
            },
            Series {
                label: "behaviour policy (mean of 20 episodes)".into(),
                points: plot::moving_average(&returns, 20),
                faint: false,
            },
        ];
        for (policy, points) in self.evaluation_curves()? {
            // Each evaluated test policy: its points (faint) and the line through them.
            series.push(Series {
                label: String::new(),
                points: points.clone(),
                faint: true,
            });
            series.push(Series {
                label: format!("test: {policy}"),
                points,
                faint: false,
            });
        }
        plot::learning_curve(&self.curve_path(), &title, "episode return", &series)
    }
}

fn append(path: &Path, text: &str) -> Result<()> {
    let mut file = OpenOptions::new()
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    file.write_all(text.as_bytes())
        .and_then(|()| file.flush())
        .with_context(|| format!("writing {}", path.display()))
}

/// TensorBoard's scalars of one `progress.csv` row: the CSV's own column names, so the two
/// cannot drift (the counters aside, and empty cells left out).
fn progress_scalars(header: &str, row: &[impl AsRef<str>]) -> Vec<(String, f64)> {
    header
        .trim_end()
        .split(',')
        .zip(row)
        .filter(|(name, _)| !matches!(*name, "iteration" | "global_step"))
        .filter_map(|(name, value)| {
            Some((
                tensorboard::progress_tag(name),
                value.as_ref().parse().ok()?,
            ))
        })
        .collect()
}

/// The lines of a log's `text` written whole: a last line without its newline is an append
/// still under way (a run read while it trains) or one a crash cut short.
fn whole_lines(text: &str) -> std::str::Lines<'_> {
    text[..text.rfind('\n').map_or(0, |end| end + 1)].lines()
}

/// The readable rows of `evaluations.csv`'s `text`, as (global step, policy, mean, std).
fn evaluation_rows(text: &str) -> impl Iterator<Item = (u64, &str, f64, f64)> {
    whole_lines(text).skip(1).filter_map(|line| {
        let f: Vec<&str> = line.split(',').collect();
        let (step, policy) = (f.get(1)?.parse().ok()?, *f.get(2)?);
        Some((
            step,
            policy,
            f.get(4)?.parse().ok()?,
            f.get(5)?.parse().ok()?,
        ))
    })
}

/// TensorBoard's scalars of one test policy's evaluation.
fn evaluation_scalars(policy: &str, mean: f64, std: f64) -> Vec<(String, f64)> {
    vec![
        (format!("eval/{policy}/mean_return"), mean),
        (format!("eval/{policy}/std_return"), std),
    ]
}

/// Keeps the header and the rows whose first field satisfies `keep`. A last row without its
/// newline is an append that a crash cut short, and goes too: its first field may be whole
/// while the rest is lost.
fn keep_rows(path: &Path, header: &str, keep: impl Fn(&str) -> bool) -> Result<()> {
    // A log missing (a run older than the file, or one deleted) starts again from its header.
    let text = match fs::read_to_string(path) {
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => String::new(),
        read => read.with_context(|| format!("reading {}", path.display()))?,
    };
    // Complete lines only: a row (or header) torn by a kill mid-write is dropped. A header
    // lost (the file emptied, or torn) is written back: else the first kept row would be
    // read as the header. A file's own header (its first field no number) stays, as the
    // run's earlier rows were written under it.
    let mut lines = whole_lines(&text).peekable();
    let mut out = match lines.next_if(|l| l.split(',').next().unwrap_or("").parse::<f64>().is_err())
    {
        Some(own) => format!("{own}\n"),
        None => header.to_owned(),
    };
    for line in lines.filter(|l| keep(l.split(',').next().unwrap_or(""))) {
        out.push_str(line);
        out.push('\n');
    }
    checkpoint::write_bytes_atomic(path, out.as_bytes())
}

/// The configuration the checkpoint at `path` (read into `contents`) was trained with.
pub fn trained_config(path: &Path, contents: &Contents) -> Result<Config> {
    Config::from_saved(contents.meta("config")?)
        .with_context(|| format!("{}: configuration", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::LossStats;

    #[test]
    fn a_log_line_still_being_written_is_not_read() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(dir.path()).unwrap();
        fs::write(
            run.episodes_path(),
            "global_step,env,return\n10,0,1.5\n20,0,2.5\n99999",
        )
        .unwrap();
        assert_eq!(run.episode_returns().unwrap(), [(10.0, 1.5), (20.0, 2.5)]);
        fs::write(run.progress_path(), "iteration,global_step\n1,2048\n2,40").unwrap();
        assert_eq!(run.trained_steps().unwrap(), 2048);
        fs::write(run.progress_path(), "iteration,global_step\n").unwrap();
        assert_eq!(run.trained_steps().unwrap(), 0, "no iteration yet");
    }

    #[test]
    fn a_held_run_folder_is_refused_to_a_second_trainer_until_let_go() {
        let dir = tempfile::tempdir().unwrap();
        let first = RunDir::create(dir.path()).unwrap().held().unwrap();
        let err = RunDir::create(dir.path()).unwrap().held().unwrap_err();
        assert!(
            err.to_string()
                .contains("is in use: another process is training this run"),
            "{err:#}"
        );
        // Nor may a second process clear it as a run that never started.
        assert!(RunDir::clear_unstarted(dir.path()).is_err());
        // A clone shares the first's lock; dropping every holder lets the folder go.
        let clone = first.clone().held().unwrap();
        drop(first);
        assert!(RunDir::create(dir.path()).unwrap().held().is_err());
        drop(clone);
        RunDir::create(dir.path()).unwrap().held().unwrap();
    }

    #[test]
    fn a_new_run_refuses_a_folder_holding_files_it_would_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("notes.txt"), "mine").unwrap();
        RunDir::create(dir.path()).expect("files no run writes are left alone");
        for file in [
            "progress.csv",
            "episodes.csv",
            "curve.png",
            "events.out.tfevents.1.ptn",
            "checkpoints/checkpoint-000001.safetensors",
        ] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join(file);
            fs::create_dir_all(path.parent().unwrap()).unwrap();
            fs::write(&path, "mine").unwrap();
            let err = RunDir::create(dir.path()).unwrap_err().to_string();
            let named = file.split('/').next().unwrap();
            assert!(
                err.contains(named) && err.contains("would overwrite"),
                "{file}: {err}"
            );
            assert_eq!(fs::read_to_string(&path).unwrap(), "mine", "{file}");
        }
    }

    #[test]
    fn an_iteration_that_averaged_no_step_logs_nan_terms_under_their_own_columns() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(dir.path()).unwrap();
        let cfg = Config::default(); // PTN, d = 2
        run.start(&cfg).unwrap();
        let nan = f64::NAN;
        let report = IterationReport {
            iteration: 1,
            iterations: 1,
            global_step: 2048,
            total_steps: 2048,
            wall_seconds: 1.0,
            sps: 2048.0,
            episodes: Vec::new(),
            recent_return: None,
            learning_rate: 3e-4,
            // What every step skipped leaves: no per-depth terms at all.
            loss: LossStats {
                total: nan,
                entropy: nan,
                approx_kl: nan,
                clip_fraction: nan,
                ..LossStats::default()
            },
            explained_variance: 0.5,
            grad_norm: nan,
            reward_scale: 2.5,
            collect_seconds: 0.1,
            targets_seconds: 0.01,
            update_seconds: 0.2,
            gradient_steps: 320,
            skipped_steps: 320,
            thread_choice: None,
        };
        run.log_iteration(&report).unwrap();
        let text = fs::read_to_string(run.progress_path()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let row: std::collections::HashMap<&str, &str> =
            lines[0].split(',').zip(lines[1].split(',')).collect();
        assert_eq!(lines[1].split(',').count(), lines[0].split(',').count());
        assert_eq!(row["policy_loss_1"], "NaN");
        assert_eq!(row["reward_loss_0"], "NaN");
        assert_eq!(row["explained_variance"], "0.5");
        assert_eq!(row["reward_scale"], "2.5");
    }

    #[test]
    fn a_checkpoint_sweeps_the_temporary_files_of_writes_cut_off_before() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(dir.path()).unwrap();
        let checkpoints = dir.path().join("checkpoints");
        let stale = checkpoints.join(".checkpoint-000002.safetensors.tmp-4242");
        fs::write(&stale, "torn").unwrap();
        let contents = Contents {
            arrays: Vec::new(),
            metadata: Default::default(),
        };
        run.write_checkpoint(3, &contents).unwrap();
        let mut left: Vec<String> = fs::read_dir(&checkpoints)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(left, ["checkpoint-000003.safetensors", "latest"]);
    }

    #[test]
    fn a_folder_no_run_made_is_never_cleared_as_an_unstarted_run() {
        for (with_checkpoints, config) in [
            (false, "[package]\nname = \"mine\"\n"),
            (true, "[package]\nname = \"mine\"\n"),
            (false, Config::default().to_toml().as_str()),
        ] {
            let dir = tempfile::tempdir().unwrap();
            if with_checkpoints {
                fs::create_dir(dir.path().join("checkpoints")).unwrap();
            }
            let files = [
                ("config.toml", config),
                ("progress.csv", "mine"),
                ("curve.png", "mine"),
            ];
            for (name, text) in files {
                fs::write(dir.path().join(name), text).unwrap();
            }
            for err in [
                RunDir::clear_unstarted(dir.path()).unwrap_err(),
                RunDir::create(dir.path()).unwrap_err(),
            ] {
                let err = format!("{err:#}");
                assert!(err.contains("is no run's folder"), "{err}");
                assert!(!err.contains("--resume-if-exists"), "{err}");
            }
            for (name, text) in files {
                assert_eq!(fs::read_to_string(dir.path().join(name)).unwrap(), text);
            }
        }
    }

    #[test]
    fn a_run_killed_in_its_first_checkpoint_is_started_over_or_kept_for_its_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(dir.path()).unwrap();
        run.start(&Config::default()).unwrap();
        let checkpoints = dir.path().join("checkpoints");
        // Killed while writing: only the temporary file is there.
        fs::write(
            checkpoints.join(".checkpoint-000001.safetensors.tmp-42"),
            "torn",
        )
        .unwrap();
        // And a resume's purge of the events file left its copy.
        fs::write(tensorboard::rewrite_file(dir.path()), "half").unwrap();
        drop(run);
        RunDir::clear_unstarted(dir.path()).unwrap();
        assert!(!tensorboard::rewrite_file(dir.path()).exists());
        let run = RunDir::create(dir.path()).expect("started over");
        run.start(&Config::default()).unwrap();
        // Killed between the checkpoint and `latest`: the checkpoint is kept, and said.
        fs::write(checkpoints.join("checkpoint-000001.safetensors"), "weights").unwrap();
        drop(run);
        let err = RunDir::clear_unstarted(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("checkpoint-000001.safetensors but no checkpoints/latest"),
            "{err}"
        );
        assert!(dir.path().join("config.toml").is_file(), "nothing removed");
    }

    #[test]
    fn a_resume_drops_the_rows_after_its_checkpoint_and_a_torn_last_row() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("progress.csv");
        let header = "iteration,global_step,loss\n";
        let keep = |text: &str| {
            fs::write(&path, text).unwrap();
            keep_rows(&path, header, |first| {
                first.parse::<u64>().is_ok_and(|i| i <= 10)
            })
            .unwrap();
            fs::read_to_string(&path).unwrap()
        };
        let rows = "1,512,0.5\n10,5120,0.25\n11,5632,0.125\n";
        assert_eq!(
            keep(&format!("{header}{rows}")),
            format!("{header}1,512,0.5\n10,5120,0.25\n")
        );
        // Killed while appending iteration 10's row, after its checkpoint: the row is gone,
        // not kept as "10,51".
        assert_eq!(
            keep(&format!("{header}1,512,0.5\n10,51")),
            format!("{header}1,512,0.5\n")
        );
        // A header torn, emptied or lost is written back; a file's own header stays.
        assert_eq!(keep("iteration,glo"), header);
        assert_eq!(keep(""), header);
        assert_eq!(keep("1,512,0.5\n"), format!("{header}1,512,0.5\n"));
        assert_eq!(keep("iteration,step\n1,512\n"), "iteration,step\n1,512\n");
        fs::remove_file(&path).unwrap();
        keep_rows(&path, header, |_| true).unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap(), header);
    }

    #[test]
    fn runs_started_in_the_same_second_get_folders_of_their_own() {
        let root = tempfile::tempdir().unwrap();
        let cfg = Config::default();
        let paths: Vec<PathBuf> = (0..3)
            .map(|_| {
                RunDir::create_under(root.path(), &cfg)
                    .unwrap()
                    .path()
                    .to_owned()
            })
            .collect();
        let mut distinct = paths.clone();
        distinct.dedup();
        assert_eq!(distinct.len(), 3, "{paths:?}");
        assert!(paths.iter().all(|p| p.join("checkpoints").is_dir()));
    }

    #[test]
    fn a_file_given_for_a_run_folder_is_refused_by_name_and_kept() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("notes");
        fs::write(&file, "mine").unwrap();
        let err = RunDir::create(&file).unwrap_err().to_string();
        assert!(
            err.contains("notes is a file") && err.contains("--run-dir"),
            "{err}"
        );
        let err = RunDir::create_under(&file, &Config::default())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("notes is a file") && err.contains("--runs"),
            "{err}"
        );
        assert_eq!(fs::read_to_string(&file).unwrap(), "mine");
    }
}
