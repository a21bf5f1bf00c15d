//! Parity of the Rust tasks with Gymnasium's own Python environments.
//!
//! For each of the eight tasks: one start state (qpos/qvel set explicitly on both sides) and
//! 1000 random actions in the action box; `ptn trace` and Gymnasium (`tests/python/gym_trace.py`,
//! in the virtual environment `tests/python/setup.sh` makes) each write a trace, and every
//! observation and reward must agree within 1e-6·(1+|x|), every flag exactly.

mod common;

use std::path::Path;
use std::process::Command;

use ptn_tasks::{Assets, Env, TaskId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const STEPS: usize = 1000;

struct Trace {
    header: String,
    rows: Vec<Vec<String>>,
}

fn read_trace(path: &Path) -> Trace {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|err| panic!("{}: {err}", path.display()));
    let mut lines = text.lines();
    let header = lines.next().expect("trace has a header").to_owned();
    let rows = lines
        .map(|l| l.split(',').map(str::to_owned).collect())
        .collect();
    Trace { header, rows }
}

fn check_parity(task: TaskId) {
    let python = common::python();
    let dir = tempfile::tempdir().unwrap();

    // The start state: a reset of the Rust task (any state inside the reset noise will do).
    let assets = Assets::locate().expect("model files must be set up (deploy/setup.sh)");
    let mut env = Env::open(task, &assets, 100 + task as u64).unwrap();
    let mut obs = vec![0.0; env.obs_dim()];
    env.reset(&mut obs);
    let init = serde_json::json!({ "qpos": env.qpos(), "qvel": env.qvel() });
    let init_path = dir.path().join("init.json");
    std::fs::write(&init_path, init.to_string()).unwrap();

    let mut rng = ChaCha8Rng::seed_from_u64(task as u64);
    let mut actions = String::new();
    for _ in 0..STEPS {
        let row: Vec<String> = env
            .action_low()
            .iter()
            .zip(env.action_high())
            .map(|(lo, hi)| rng.random_range(*lo..=*hi).to_string())
            .collect();
        actions.push_str(&row.join(","));
        actions.push('\n');
    }
    let actions_path = dir.path().join("actions.csv");
    std::fs::write(&actions_path, actions).unwrap();

    let ours = dir.path().join("rust.csv");
    let theirs = dir.path().join("gymnasium.csv");
    common::succeed(
        Command::new(env!("CARGO_BIN_EXE_ptn"))
            .args(["trace", "--env", task.name(), "--init"])
            .args([
                &init_path,
                Path::new("--actions"),
                &actions_path,
                Path::new("--out"),
                &ours,
            ]),
    );
    common::succeed(
        Command::new(python)
            .arg(common::repo_root().join("tests/python/gym_trace.py"))
            .args(["--env", task.name(), "--init"])
            .args([
                &init_path,
                Path::new("--actions"),
                &actions_path,
                Path::new("--out"),
                &theirs,
            ]),
    );

    let (ours, theirs) = (read_trace(&ours), read_trace(&theirs));
    assert_eq!(ours.header, theirs.header, "{task}: columns differ");
    assert_eq!(ours.rows.len(), STEPS + 1, "{task}: rust trace length");
    assert_eq!(
        theirs.rows.len(),
        STEPS + 1,
        "{task}: gymnasium trace length"
    );
    let columns: Vec<&str> = ours.header.split(',').collect();
    let mut terminations = 0;
    for (step, (a, b)) in ours.rows.iter().zip(&theirs.rows).enumerate() {
        assert_eq!(a.len(), columns.len(), "{task}: step {step} width");
        assert_eq!(
            b.len(),
            columns.len(),
            "{task}: step {step} width (gymnasium)"
        );
        assert_eq!(a[..1], b[..1], "{task}: step numbering");
        assert_eq!(
            a[2..4],
            b[2..4],
            "{task}: step {step}: (terminated, truncated) differ"
        );
        terminations += (a[2] == "true") as usize;
        for column in std::iter::once(1).chain(4..columns.len()) {
            let x: f64 = a[column].parse().unwrap();
            let y: f64 = b[column].parse().unwrap();
            assert!(
                (x - y).abs() <= 1e-6 * (1.0 + y.abs()),
                "{task}: step {step}: {} is {x} in Rust, {y} in Gymnasium",
                columns[column]
            );
        }
    }
    let last = &ours.rows[STEPS];
    assert_eq!(
        last[3], "true",
        "{task}: the time limit truncates step {STEPS}"
    );
    eprintln!("{task}: {STEPS} steps agree ({terminations} of them flagged terminated)");
}

macro_rules! parity_tests {
    ($($name:ident => $task:expr),* $(,)?) => {
        $(#[test] fn $name() { check_parity($task); })*
    };
}

parity_tests! {
    hopper => TaskId::Hopper,
    walker2d => TaskId::Walker2d,
    swimmer => TaskId::Swimmer,
    half_cheetah => TaskId::HalfCheetah,
    inverted_pendulum => TaskId::InvertedPendulum,
    inverted_double_pendulum => TaskId::InvertedDoublePendulum,
    ant => TaskId::Ant,
    humanoid => TaskId::Humanoid,
}
