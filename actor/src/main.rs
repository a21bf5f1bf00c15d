//! The actor service: steps MuJoCo tasks with the behaviour policy and streams trajectory
//! segments to the learner. It lands with the distributed actor–learner work; until then this
//! binary only says so.

fn main() -> std::process::ExitCode {
    eprintln!("ptn-actor: the distributed actor is not available yet; use `ptn rollout` for now");
    std::process::ExitCode::from(2)
}
