//! What every `ptn` process shares, whatever its role: how it logs, how it learns it should
//! stop, how its children end with it, and how it prints result lines.

/// `println!` that hands back the write's error instead of panicking: output cut off by its
/// reader (`| head`) then ends the command quietly (the `ptn` command exits 0 on a broken
/// pipe).
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout(), $($arg)*)
    }};
}

/// `eprintln!` for progress and notices that never ends the process: a closed stderr
/// (`2>&1 | head`) loses the line, while the training or the grid behind it goes on to its
/// checkpoint.
#[macro_export]
macro_rules! note {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

/// Logs to stderr through `tracing`: readable lines by default (`RUST_LOG` filters),
/// one JSON object per line with `PTN_LOG_FORMAT=json`.
pub fn init_logging() {
    use std::io::IsTerminal;
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Its default reports a failed write with `eprintln!`, which panics on a closed pipe.
        .log_internal_errors(false);
    if std::env::var("PTN_LOG_FORMAT").is_ok_and(|f| f == "json") {
        builder.json().init();
    } else {
        builder.with_ansi(std::io::stderr().is_terminal()).init();
    }
}

/// Completes on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
}

/// Makes a child process get SIGTERM when the thread that started it ends (the parent was
/// killed, say), so that no orphaned trainer or actor keeps running on its own.
pub fn die_with_parent(command: &mut std::process::Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: prctl is async-signal-safe and touches no memory of the parent.
    unsafe {
        command.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) == -1 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}
