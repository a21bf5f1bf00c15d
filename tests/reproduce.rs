//! `ptn reproduce` on a tiny grid (two runs of a few thousand steps): the runs train through
//! the distributed trainer, the results folder holds every output, finished runs are kept on
//! a second call, an interrupted grid resumes, and bad names are refused.

mod common;

use std::fs;
use std::path::Path;
use std::process::{Command, Output};

fn reproduce(out: &Path, extra: &[&str]) -> Output {
    reproduce_for(out, "4096", extra)
}

fn reproduce_for(out: &Path, steps: &str, extra: &[&str]) -> Output {
    reproduce_evaluating(out, steps, "2", extra)
}

/// The tiny grid of `steps` steps a run, each evaluated on `episodes` episodes.
fn reproduce_evaluating(out: &Path, steps: &str, episodes: &str, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ptn"))
        .args([
            "reproduce",
            "--tasks",
            "InvertedPendulum-v4",
            "--algos",
            "ppo,ptn",
            "--seeds",
            "3",
            "--steps",
            steps,
            "--eval-episodes",
            episodes,
            "--out",
        ])
        .arg(out)
        .args(extra)
        .output()
        .expect("ptn runs")
}

fn ok(output: Output) -> String {
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "ptn reproduce failed:\n{stderr}");
    stderr
}

/// The commit `ptn --version` says the binary is built from, checked against git's HEAD.
fn built_commit() -> String {
    let version = Command::new(env!("CARGO_BIN_EXE_ptn"))
        .arg("--version")
        .output()
        .unwrap();
    let version = String::from_utf8(version.stdout).unwrap();
    let head = Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .unwrap();
    let head = String::from_utf8(head.stdout).unwrap();
    assert_eq!(
        version,
        format!(
            "ptn {} (commit {})\n",
            env!("CARGO_PKG_VERSION"),
            head.trim()
        )
    );
    head.trim().to_owned()
}

#[test]
fn a_tiny_grid_trains_reports_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("grid");
    // A planning table for the report's verdicts to read.
    let tables = dir.path().join("tables");
    let table2 = tables.join("table2").join("InvertedPendulum-v4");
    fs::create_dir_all(&table2).unwrap();
    fs::write(
        table2.join("table2.csv"),
        "task,backup,branches,model_means,weight_init\n\
         InvertedPendulum-v4,PiQ,1,900;910;920,pytorch\n\
         InvertedPendulum-v4,PiQ,5,990;1000;1000,pytorch\n\
         InvertedPendulum-v4,Q,1,900;910;920,pytorch\nInvertedPendulum-v4,Q,5,800;810;820,pytorch\n",
    )
    .unwrap();
    let log = ok(reproduce(
        &out,
        &["--jobs", "2", "--tables", tables.to_str().unwrap()],
    ));
    assert!(log.contains("2 runs, 2 to train"), "{log}");

    let csv = fs::read_to_string(out.join("results.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 2, "{csv}");
    for row in &rows {
        assert_eq!(row[0], "InvertedPendulum-v4");
        assert_eq!(row[3], "4096", "steps column: {csv}");
        let model_free: f64 = row[6].parse().unwrap();
        assert!(model_free > 0.0, "a return is positive on this task: {csv}");
        // The tree policy is evaluated for PTN only.
        assert_eq!(row[8].is_empty(), row[1] == "ppo", "{csv}");
        assert_eq!(
            row[11], "pytorch",
            "the init today's default starts from: {csv}"
        );
    }
    for (name, row) in ["InvertedPendulum-v4-ppo-s3", "InvertedPendulum-v4-ptn-s3"]
        .iter()
        .zip(&rows)
    {
        let run = out.join("runs").join(name);
        assert!(run.join("final.json").is_file());
        // Two runs side by side: each update gets its share of the cores.
        let cores = std::thread::available_parallelism().unwrap().get();
        let config = fs::read_to_string(run.join("config.toml")).unwrap();
        let threads = if cores / 2 >= 2 { 0 } else { 1 };
        assert!(
            config.contains(&format!("update_threads = {threads}\n")),
            "{config}"
        );
        // Trained by a learner with a local actor: the learner logs every iteration.
        let progress = fs::read_to_string(run.join("progress.csv")).unwrap();
        assert_eq!(
            progress.lines().count(),
            1 + 2,
            "two iterations of 2048:\n{progress}"
        );
        // results.csv's training time is the run's own, its last logged wall_seconds.
        let wall: f64 = progress
            .lines()
            .last()
            .unwrap()
            .split(',')
            .nth(2)
            .unwrap()
            .parse()
            .unwrap();
        let reported: f64 = row[4].parse().unwrap();
        assert!(
            (reported - wall).abs() < 0.051,
            "{reported} vs {wall}: {csv}"
        );
        // The commit that trained it: the one `ptn --version` names, the checkout's HEAD.
        assert_eq!(
            fs::read_to_string(run.join("commits")).unwrap(),
            format!("{}\n", built_commit()),
            "the commit that trained {name}"
        );
    }
    // Each finished run's final policy is in the zoo, without the optimiser's state, and
    // listed in its manifest.
    let manifest: Vec<serde_json::Value> =
        serde_json::from_str(&fs::read_to_string(out.join("zoo/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest.len(), 2, "{manifest:?}");
    for entry in &manifest {
        let file = out.join("zoo").join(entry["file"].as_str().unwrap());
        let policy = fs::read(&file).unwrap();
        let header_len = u64::from_le_bytes(policy[..8].try_into().unwrap()) as usize;
        let header = String::from_utf8_lossy(&policy[8..8 + header_len]);
        assert!(
            header.contains("model.") && header.contains("obs_norm.mean"),
            "{header}"
        );
        assert!(!header.contains("adam."), "{}: {header}", file.display());
        assert_eq!(entry["steps"], 4096);
        assert_eq!(entry["commits"].as_array().unwrap().len(), 1, "{entry}");
    }
    let report = fs::read_to_string(out.join("report.md")).unwrap();
    let row = report
        .lines()
        .find(|l| l.starts_with("| InvertedPendulum-v4 | ptn | 1 | 4096 |"))
        .unwrap_or_else(|| panic!("no row of the PTN cell: {report}"));
    // Training, model-free and π-Q d2 b5: one seed's value alone, no "± 0.0".
    let ours: Vec<&str> = row.split('|').map(str::trim).skip(5).take(3).collect();
    assert!(
        ours.iter()
            .all(|c| c.ends_with(" (one seed)") && !c.contains('±')),
        "one seed's cell shows its value alone: {row}"
    );
    assert!(report.contains("paper 1000.0 ± 0.0"), "{report}");
    assert!(
        report.contains("`zoo/` holds the final policy of 2 of these 2 runs"),
        "{report}"
    );
    // The claims' verdicts: from the grid, and from the planning table given.
    assert!(
        report.contains(
            "(Figure 5)\n\nReproduces on 0, within noise on 0, does not on 0; not measured on \
             InvertedPendulum-v4."
        ),
        "no PPN run, no Figure 5 verdict: {report}"
    );
    assert!(
        report.contains("| InvertedPendulum-v4 | reproduces | b5 − b1 +86.7 ± 3.3 over 3 models |"),
        "{report}"
    );
    for figure in [
        "figure5-InvertedPendulum-v4.png",
        "figure5-all-tasks.png",
        "final-returns.png",
    ] {
        let bytes = fs::read(out.join(figure)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{figure}");
    }

    // A second call keeps both finished runs untouched.
    let before = fs::read(out.join("runs/InvertedPendulum-v4-ptn-s3/final.json")).unwrap();
    let log = ok(reproduce(&out, &[]));
    assert!(log.contains("2 runs, 0 to train"), "{log}");
    assert_eq!(
        before,
        fs::read(out.join("runs/InvertedPendulum-v4-ptn-s3/final.json")).unwrap()
    );
    // A call with other settings may not keep them as its own: its report would credit them
    // with returns they were not trained for. (That call's one core a run, not the first's
    // share of two, changes no result, and was let through above.)
    let refused = reproduce(&out, &["--set", "learning_rate=1e-3"]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success()
            && err.contains(
                "InvertedPendulum-v4-ppo-s3 was started with learning_rate = 0.0003, where this \
                 call gives learning_rate = 0.001"
            )
            && err.contains("--set learning_rate=0.0003"),
        "{err}"
    );
    // Nor one evaluating on another number of episodes.
    let refused = reproduce_evaluating(&out, "4096", "3", &[]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success()
            && err.contains(
                "InvertedPendulum-v4-ppo-s3 was evaluated on 2 episodes, not 3; give \
                 --eval-episodes 2"
            ),
        "{err}"
    );
    assert_eq!(
        before,
        fs::read(out.join("runs/InvertedPendulum-v4-ptn-s3/final.json")).unwrap()
    );

    // A zoo entry that is not its run's final policy (the run was trained again) is
    // replaced from the run's checkpoint, so it agrees with the manifest again.
    let zoo = out.join("zoo");
    let (ppo_entry, ptn_entry) = (
        zoo.join("InvertedPendulum-v4-ppo-s3.safetensors"),
        zoo.join("InvertedPendulum-v4-ptn-s3.safetensors"),
    );
    let ptn_policy = fs::read(&ptn_entry).unwrap();
    fs::copy(&ppo_entry, &ptn_entry).unwrap();
    let log = ok(reproduce(&out, &[]));
    assert!(
        log.contains("InvertedPendulum-v4-ptn-s3: final policy →"),
        "{log}"
    );
    assert!(
        !log.contains("InvertedPendulum-v4-ppo-s3: final policy →"),
        "{log}"
    );
    assert_ne!(fs::read(&ptn_entry).unwrap(), fs::read(&ppo_entry).unwrap());
    assert_eq!(
        fs::read(&ptn_entry).unwrap().len(),
        ptn_policy.len(),
        "the PTN policy is back"
    );

    // A run interrupted after its checkpoint (no final.json yet) resumes from it and is
    // evaluated; its log rows are not duplicated.
    fs::remove_file(out.join("runs/InvertedPendulum-v4-ppo-s3/final.json")).unwrap();
    let log = ok(reproduce(&out, &[]));
    assert!(log.contains("2 runs, 1 to train"), "{log}");
    let progress =
        fs::read_to_string(out.join("runs/InvertedPendulum-v4-ppo-s3/progress.csv")).unwrap();
    assert_eq!(progress.lines().count(), 3, "{progress}");
    assert!(
        out.join("runs/InvertedPendulum-v4-ppo-s3/final.json")
            .is_file()
    );

    // A half-trained run asked for another budget is refused too, pointing at the flag that
    // would let it go on.
    let outcome_path = out.join("runs/InvertedPendulum-v4-ppo-s3/final.json");
    let outcome = fs::read(&outcome_path).unwrap();
    fs::remove_file(&outcome_path).unwrap();
    let refused = reproduce_for(&out, "8192", &[]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success()
            && err.contains(
                "was started with total_steps = 4096, where this call gives total_steps = 8192; \
                 use another --out, or the run's own setting (--steps 4096)"
            ),
        "{err}"
    );
    fs::write(&outcome_path, outcome).unwrap();

    // A run whose checkpoint pointer is lost is refused, not cleared: its checkpoints stay.
    let run = out.join("runs/InvertedPendulum-v4-ppo-s3");
    let (outcome, latest) = (
        fs::read(run.join("final.json")).unwrap(),
        fs::read(run.join("checkpoints/latest")).unwrap(),
    );
    let kept: Vec<_> = fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    fs::remove_file(run.join("final.json")).unwrap();
    fs::write(run.join("checkpoints/latest"), "").unwrap();
    let refused = reproduce(&out, &[]);
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("holds checkpoints but cannot be resumed"),
        "{err}"
    );
    for name in &kept {
        assert!(run.join("checkpoints").join(name).is_file(), "{name:?}");
    }
    fs::write(run.join("checkpoints/latest"), latest).unwrap();
    fs::write(run.join("final.json"), outcome).unwrap();

    // Asking the same folder for another budget is refused, naming the run.
    let refused = reproduce_for(&out, "8192", &[]);
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("was trained for 4096 steps, not 8192"),
        "{err}"
    );

    // A call for part of the folder's grid still reports its other finished runs (results.csv
    // and the zoo's manifest keep their rows); a run of another budget, or in a folder not
    // named after it, is left out, and said so.
    let other = out.join("runs/InvertedPendulum-v4-ptn-s4");
    copy_dir(&out.join("runs/InvertedPendulum-v4-ptn-s3"), &other);
    edit_outcome(&other, &[("seed", 4.into()), ("steps", 8192.into())]);
    // A folder renamed by hand: its outcome is another run's.
    copy_dir(
        &out.join("runs/InvertedPendulum-v4-ppo-s3"),
        &out.join("runs/InvertedPendulum-v4-ppo-s9"),
    );
    let log = ok(Command::new(env!("CARGO_BIN_EXE_ptn"))
        .args([
            "reproduce",
            "--report-only",
            "--tasks",
            "InvertedPendulum-v4",
        ])
        .args(["--algos", "ppo", "--seeds", "3", "--steps", "4096", "--out"])
        .arg(&out)
        .output()
        .unwrap());
    assert!(
        log.contains("1 of 1 runs finished, reported with 1 more finished runs"),
        "{log}"
    );
    assert!(
        log.contains("InvertedPendulum-v4-ptn-s4: trained for 8192 steps, not 4096"),
        "{log}"
    );
    assert!(
        log.contains(
            "InvertedPendulum-v4-ppo-s9: its final.json is the outcome of \
             InvertedPendulum-v4-ppo-s3; left out"
        ),
        "{log}"
    );
    let csv = fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 2, "{csv}");

    // A report of another budget leaves out the runs this call names too, and with nothing
    // left to report it fails and leaves the folder's report as it was.
    let report = fs::read(out.join("report.md")).unwrap();
    let refused = Command::new(env!("CARGO_BIN_EXE_ptn"))
        .args([
            "reproduce",
            "--report-only",
            "--tasks",
            "InvertedPendulum-v4",
        ])
        .args([
            "--algos", "ppo", "--seeds", "3", "--steps", "1000000", "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "{err}");
    assert!(
        err.contains("InvertedPendulum-v4-ppo-s3: trained for 4096 steps, not 1000000")
            && err.contains("no run of 1000000 steps has finished"),
        "{err}"
    );
    assert_eq!(fs::read(out.join("report.md")).unwrap(), report);
    assert_eq!(fs::read_to_string(out.join("results.csv")).unwrap(), csv);
    assert!(csv.contains("InvertedPendulum-v4,ptn,3,"), "{csv}");
    // Nor does a setting that only training could use change it in silence.
    let refused = Command::new(env!("CARGO_BIN_EXE_ptn"))
        .args(["reproduce", "--report-only", "--set", "epochs=3", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success()
            && err.contains("--set shapes the runs it trains, and --report-only trains none"),
        "{err}"
    );
    for flag in ["--jobs", "--actors", "--eval-episodes"] {
        let refused = Command::new(env!("CARGO_BIN_EXE_ptn"))
            .args(["reproduce", "--report-only", flag, "2", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&refused.stderr);
        assert!(
            !refused.status.success() && err.contains("cannot be used with") && err.contains(flag),
            "{flag}: {err}"
        );
    }
    assert_eq!(fs::read(out.join("report.md")).unwrap(), report);
    let manifest: Vec<serde_json::Value> =
        serde_json::from_str(&fs::read_to_string(out.join("zoo/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest.len(), 2, "{manifest:?}");
}

fn copy_dir(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for entry in fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// A folder of deeper runs (a Table 3 grid) names its depth and leaves the claims' verdicts to
/// the d = 2 grid's report, which would otherwise read its runs as d = 2's.
#[test]
fn a_grid_at_another_depth_leaves_the_verdicts_to_the_d2_grid() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("depth3");
    ok(Command::new(env!("CARGO_BIN_EXE_ptn"))
        .args([
            "reproduce",
            "--tasks",
            "InvertedPendulum-v4",
            "--algos",
            "ppo,ptn",
        ])
        .args(["--seeds", "3", "--steps", "4096", "--eval-episodes", "2"])
        // The grid's depth is its PTN runs'; its PPO run, which has none, trains all the same.
        // A --set of what the grid gives by default (update_threads) replaces it.
        .args(["--set", "depth=3", "--set", "update_threads=1", "--out"])
        .arg(&out)
        .output()
        .unwrap());
    for (run, depth) in [("ppo", 2), ("ptn", 3)] {
        let config = out.join(format!("runs/InvertedPendulum-v4-{run}-s3/config.toml"));
        let config = fs::read_to_string(config).unwrap();
        assert!(
            config.contains(&format!("depth = {depth}\n"))
                && config.contains("update_threads = 1\n"),
            "{config}"
        );
    }
    let report = fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        report.contains("These PTN and PPN runs train at depth 3, not the grid's d = 2"),
        "{report}"
    );
    assert!(!report.contains("(Figure 5)\n\nReproduces"), "{report}");
}

/// Sets `fields` of a (copied) run's `final.json`.
fn edit_outcome(run: &Path, fields: &[(&str, serde_json::Value)]) {
    let path = run.join("final.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
    for (name, value) in fields {
        json[*name] = value.clone();
    }
    fs::write(&path, json.to_string()).unwrap();
}

/// `--baseline`: another folder's runs of the same cells beside this folder's, the difference
/// with its standard error and a verdict, and both folders' curves.
#[test]
fn a_baseline_folder_is_compared_cell_by_cell() {
    let dir = tempfile::tempdir().unwrap();
    let (out, base) = (dir.path().join("setting"), dir.path().join("baseline"));
    let grid = |folder: &Path, seeds: &str| {
        let mut args: Vec<String> = ["reproduce", "--tasks", "InvertedPendulum-v4"]
            .into_iter()
            .chain([
                "--algos", "ppo", "--seeds", seeds, "--steps", "4096", "--out",
            ])
            .map(str::to_owned)
            .collect();
        args.push(folder.display().to_string());
        args
    };
    let args = |folder: &Path| grid(folder, "3,4");
    let first = ok(Command::new(env!("CARGO_BIN_EXE_ptn"))
        .args(grid(&out, "3"))
        .args(["--eval-episodes", "2"])
        .output()
        .unwrap());
    assert!(first.contains("1 runs, 1 to train"), "{first}");
    // Two seeds in each folder, their returns set so that training moved beyond the noise
    // and the mean action did not.
    let trained = out.join("runs/InvertedPendulum-v4-ppo-s3");
    for (folder, returns) in [
        (&out, [(100.0, 200.0), (110.0, 210.0)]),
        (&base, [(300.0, 200.0), (310.0, 212.0)]),
    ] {
        for (seed, (train, model_free)) in [3, 4].into_iter().zip(returns) {
            let run = folder.join(format!("runs/InvertedPendulum-v4-ppo-s{seed}"));
            if run != trained {
                copy_dir(&trained, &run);
            }
            edit_outcome(
                &run,
                &[
                    ("seed", seed.into()),
                    ("train_return", train.into()),
                    ("model_free_return", model_free.into()),
                ],
            );
        }
    }
    let mut report_args = args(&out);
    report_args.extend(["--report-only".into(), "--baseline".into()]);
    report_args.push(base.display().to_string());
    ok(Command::new(env!("CARGO_BIN_EXE_ptn"))
        .args(&report_args)
        .output()
        .unwrap());
    let report = fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("## Against the baseline"), "{report}");
    // Training: 105 against 305, errors 5 and 5; the mean action: 205 against 206.
    assert!(
        report.contains(
            "| InvertedPendulum-v4 | ppo | 2 / 2 | 105.0 ± 5.0 | 305.0 ± 5.0 | -200.0 ± 7.1 | lower \
             | 205.0 ± 5.0 | 206.0 ± 6.0 | -1.0 ± 7.8 | within noise |"
        ),
        "{report}"
    );
    let figure = fs::read(out.join("against-baseline-InvertedPendulum-v4.png")).unwrap();
    assert_eq!(&figure[1..4], b"PNG");
    assert!(report.contains("![against the baseline](against-baseline-InvertedPendulum-v4.png)"));

    // A folder that is not a results folder, one with no finished run, or the --out folder
    // itself, is refused, naming it.
    let empty = dir.path().join("empty");
    fs::create_dir_all(empty.join("runs")).unwrap();
    for (baseline, says) in [
        (dir.path().join("nowhere"), "no runs/ folder there"),
        (empty, "has finished there"),
        (out.clone(), "is the --out folder itself"),
    ] {
        let before = fs::read_to_string(out.join("report.md")).unwrap();
        let mut bad = args(&out);
        bad.extend(["--report-only".into(), "--baseline".into()]);
        bad.push(baseline.display().to_string());
        let refused = Command::new(env!("CARGO_BIN_EXE_ptn"))
            .args(&bad)
            .output()
            .unwrap();
        assert!(!refused.status.success());
        let err = String::from_utf8_lossy(&refused.stderr);
        assert!(err.contains(says) && err.contains("--baseline"), "{err}");
        assert_eq!(before, fs::read_to_string(out.join("report.md")).unwrap());
    }
}

#[test]
fn unknown_tasks_and_algorithms_are_refused_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("grid");
    // The helper already names InvertedPendulum-v4, ppo and ptn, and seed 3: naming one again
    // would train the same run twice over.
    for (flag, value, says) in [
        ("--tasks", "Hoppr-v4", "Hoppr-v4"),
        ("--algos", "dqn", "dqn"),
        (
            "--tasks",
            "InvertedPendulum-v4",
            "--tasks names InvertedPendulum-v4 twice",
        ),
        ("--algos", "ptn", "--algos names ptn twice"),
        ("--seeds", "3", "--seeds names 3 twice"),
        // What the grid's flags give, or a setting no run could start with.
        (
            "--set",
            "env=Hopper-v4",
            "--set env=Hopper-v4: the grid gives every run its env; use --tasks",
        ),
        ("--set", "total_steps=5", "use --steps"),
        ("--set", "depht=5", "unknown field `depht`"),
        ("--set", "minibatch_size=0", "minibatch_size"),
        // Actors that no run's learner could take.
        (
            "--actors",
            "3",
            "num_envs (1) must be a multiple of --actors (3)",
        ),
        ("--actors", "100000", "100000 is not in 1..=64"),
        (
            "--tables",
            "no-such-tables",
            "--tables no-such-tables: no such folder",
        ),
        (
            "--tables",
            concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml"),
            "Cargo.toml: not a folder",
        ),
    ] {
        let output = reproduce(&out, &[flag, value]);
        assert!(!output.status.success());
        let err = String::from_utf8_lossy(&output.stderr);
        assert!(err.contains(says), "{flag} {value}: {err}");
        assert!(
            !out.join("runs").exists(),
            "nothing was created for {flag} {value}"
        );
    }
}

/// `--report-only` on a folder with no runs says so and makes no folders there.
#[test]
fn a_report_of_nothing_makes_no_folders() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    common::fail_saying(
        Command::new(env!("CARGO_BIN_EXE_ptn"))
            .args(["reproduce", "--report-only", "--out"])
            .arg(&out),
        "it has no runs folder",
    );
    assert!(!out.exists(), "{} made", out.display());
}

/// `--report-only` reads final.json files as claims to check: one that names another run
/// than its folder's is left out with a note, one with no evaluation episodes is refused.
#[test]
fn a_final_json_that_lies_about_its_run_is_left_out_or_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    for seed in [0, 1] {
        let name = format!("Hopper-v4-ppo-s{seed}");
        let from = common::repo_root()
            .join("results/reproduce/runs")
            .join(&name);
        let to = out.join("runs").join(&name);
        fs::create_dir_all(&to).unwrap();
        for file in ["config.toml", "episodes.csv", "progress.csv", "final.json"] {
            fs::copy(from.join(file), to.join(file)).unwrap();
        }
    }
    let final_json = out.join("runs/Hopper-v4-ppo-s0/final.json");
    let truth = fs::read_to_string(&final_json).unwrap();
    let report = |edited: String| {
        fs::write(&final_json, edited).unwrap();
        Command::new(env!("CARGO_BIN_EXE_ptn"))
            .args(["reproduce", "--report-only", "--out"])
            .arg(&out)
            .output()
            .unwrap()
    };
    let claimed = truth.replacen("\"seed\": 0", "\"seed\": 1", 1);
    assert_ne!(claimed, truth, "the fixture's final.json names its seed");
    let output = report(claimed);
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{err}");
    assert!(
        err.contains("Hopper-v4-ppo-s0: its final.json is the outcome of Hopper-v4-ppo-s1"),
        "{err}"
    );
    let csv = fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.matches("Hopper-v4,ppo,").count(), 1, "{csv}");
    let episodes = truth
        .lines()
        .find(|l| l.contains("\"eval_episodes\""))
        .expect("the fixture names its episodes")
        .to_owned();
    let comma = if episodes.ends_with(',') { "," } else { "" };
    let output = report(truth.replace(&episodes, &format!("  \"eval_episodes\": 0{comma}")));
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success()
            && err.contains("is not a run outcome")
            && err.contains("eval_episodes 0"),
        "{err}"
    );
}

/// The mean return of a run's last 100 training episodes, read from its `episodes.csv`.
fn last_100_mean(run: &Path) -> f64 {
    let text = fs::read_to_string(run.join("episodes.csv")).unwrap();
    let returns: Vec<f64> = text
        .lines()
        .skip(1)
        .map(|line| line.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    let tail = &returns[returns.len() - 100..];
    tail.iter().sum::<f64>() / 100.0
}

#[test]
fn compare_groups_seeds_draws_them_and_names_what_it_cannot_read() {
    let runs = common::repo_root().join("results/reproduce/runs");
    let dir = tempfile::tempdir().unwrap();
    // A run that has not finished an episode: its logs hold their headers only.
    let unstarted = dir.path().join("runs/Hopper-v4-ppo-s9");
    fs::create_dir_all(&unstarted).unwrap();
    let ppo_s0 = runs.join("Hopper-v4-ppo-s0");
    fs::copy(ppo_s0.join("config.toml"), unstarted.join("config.toml")).unwrap();
    for log in ["progress.csv", "episodes.csv"] {
        let text = fs::read_to_string(ppo_s0.join(log)).unwrap();
        let header = text.lines().next().unwrap();
        fs::write(unstarted.join(log), format!("{header}\n")).unwrap();
    }
    let figure = dir.path().join("hopper.png");
    let mut command = Command::new(env!("CARGO_BIN_EXE_ptn"));
    command.arg("compare");
    for algo in ["ppo", "ptn"] {
        for seed in 0..3 {
            command.arg(runs.join(format!("Hopper-v4-{algo}-s{seed}")));
        }
    }
    // The unstarted run, found two levels down.
    let output = command
        .arg(dir.path())
        .arg("--out")
        .arg(&figure)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    for (algo, label, runs_in_group) in [("ppo", "PPO ", 4), ("ptn", "PTN d=2 ", 3)] {
        let finals: Vec<f64> = (0..3)
            .map(|seed| last_100_mean(&runs.join(format!("Hopper-v4-{algo}-s{seed}"))))
            .collect();
        let mean = finals.iter().sum::<f64>() / 3.0;
        let std = (finals.iter().map(|f| (f - mean).powi(2)).sum::<f64>() / 3.0).sqrt();
        let row = stdout
            .lines()
            .find(|l| l.starts_with("Hopper-v4") && l.contains(label))
            .unwrap_or_else(|| panic!("no {label} row in:\n{stdout}"));
        // The unstarted PPO run is a fourth run of its group, with no return.
        assert!(
            row.contains(&format!(" {runs_in_group} "))
                && row.contains(" 999424 ")
                && row.ends_with(&format!("{mean:.1} ± {std:.1}")),
            "{algo}: {row}"
        );
    }
    assert!(
        stdout.contains("Hopper-v4-ppo-s9: no finished episode yet"),
        "{stdout}"
    );
    let png = fs::read(&figure).unwrap();
    assert!(png.starts_with(b"\x89PNG"), "a PNG figure");

    // What is no run is named, and nothing is drawn.
    let empty = dir.path().join("empty");
    fs::create_dir(&empty).unwrap();
    let broken = dir.path().join("broken");
    fs::create_dir(&broken).unwrap();
    fs::write(broken.join("config.toml"), "algo = 'sarsa'").unwrap();
    for (path, needle) in [
        (dir.path().join("missing"), "missing: no such folder"),
        (figure.clone(), "hopper.png is a file, not a run folder"),
        (
            empty.clone(),
            "empty is no run folder (no config.toml) and holds none",
        ),
        (broken.clone(), "broken/config.toml"),
    ] {
        let out = dir.path().join("never.png");
        common::fail_saying(
            Command::new(env!("CARGO_BIN_EXE_ptn"))
                .arg("compare")
                .arg(&path)
                .arg("--out")
                .arg(&out),
            needle,
        );
        assert!(!out.exists(), "{}: no figure", path.display());
    }
}
