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

/// Refuses a path that is not a regular file, before anything opens it: a FIFO would block
/// the reader for ever, a device (`/dev/zero`) would never end.
pub fn regular_file(path: &std::path::Path) -> Result<(), String> {
    let meta = std::fs::metadata(path).map_err(|e| format!("{}: {e}", path.display()))?;
    if meta.is_file() {
        Ok(())
    } else if meta.is_dir() {
        Err(format!("{} is a folder, not a file", path.display()))
    } else {
        Err(format!("{} is not a regular file", path.display()))
    }
}

/// A small input read whole (a token, a pointer to a checkpoint): a regular file of at most
/// `limit` bytes, as text, so a wrong path gets an error naming it instead of a hang or a
/// process that fills memory.
pub fn read_small_file(path: &std::path::Path, limit: u64) -> Result<String, String> {
    use std::io::Read as _;
    regular_file(path)?;
    let mut text = String::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(limit + 1).read_to_string(&mut text))
        .map_err(|e| format!("reading {}: {e}", path.display()))?;
    if text.len() as u64 > limit {
        return Err(format!("{} is longer than {limit} bytes", path.display()));
    }
    Ok(text)
}

/// A value as an error message quotes it: whole when short, else its start and its length,
/// so that a megabyte of bad input gives a line, not a megabyte, of message.
pub fn quoted(value: &str) -> String {
    const SHOWN: usize = 40;
    match value.char_indices().nth(SHOWN) {
        None => format!("'{value}'"),
        Some((cut, _)) => format!("'{}…' ({} bytes)", &value[..cut], value.len()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_inputs_are_regular_files_within_their_limit() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("token");
        std::fs::write(&file, "s3cret\n").unwrap();
        assert_eq!(read_small_file(&file, 7).unwrap(), "s3cret\n");
        let err = read_small_file(&file, 6).unwrap_err();
        assert!(err.ends_with("token is longer than 6 bytes"), "{err}");
        let err = read_small_file(dir.path(), 100).unwrap_err();
        assert!(err.ends_with("is a folder, not a file"), "{err}");
        let err = read_small_file(std::path::Path::new("/dev/zero"), 100).unwrap_err();
        assert_eq!(err, "/dev/zero is not a regular file");
        let fifo = dir.path().join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid, NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let err = read_small_file(&fifo, 100).unwrap_err();
        assert!(err.ends_with("fifo is not a regular file"), "{err}");
        let err = read_small_file(&dir.path().join("missing"), 100).unwrap_err();
        assert!(err.contains("missing: No such file"), "{err}");
        std::fs::write(&file, [0xff, 0xfe]).unwrap();
        let err = read_small_file(&file, 100).unwrap_err();
        assert!(err.contains("reading") && err.contains("UTF-8"), "{err}");
    }

    #[test]
    fn long_values_are_quoted_cut_short() {
        assert_eq!(quoted("1.5x"), "'1.5x'");
        let long = "9".repeat(1_000_000);
        let shown = quoted(&long);
        assert_eq!(shown, format!("'{}…' (1000000 bytes)", "9".repeat(40)));
        // Cut at a character boundary.
        assert!(quoted(&"é".repeat(50)).starts_with(&format!("'{}…'", "é".repeat(40))));
    }
}
