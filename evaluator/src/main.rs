//! The evaluator service: runs the tree-planning test policy and answers gRPC queries. It
//! lands with the planning work; until then this binary only says so.

fn main() -> std::process::ExitCode {
    eprintln!("ptn-evaluator: the evaluator is not available yet");
    std::process::ExitCode::from(2)
}
