//! `ptn-evaluator`: the evaluator service on its own (also `ptn evaluator`).

use clap::Parser;

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    ptn_process::init_logging();
    let args = ptn_evaluator::Args::parse();
    ptn_evaluator::serve(args, ptn_process::shutdown_signal()).await
}
