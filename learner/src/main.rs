//! The learner service: optimises the PTN loss on the actors' segments and publishes weights.
//! It lands with the learning work; until then this binary only says so.

fn main() -> std::process::ExitCode {
    eprintln!("ptn-learner: the learner is not available yet");
    std::process::ExitCode::from(2)
}
