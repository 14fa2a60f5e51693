//! The `gse` binary: parse arguments, call the library, map the outcome to an exit
//! code (0 ok, 1 a check failed, 2 usage, I/O or internal error).
//!
//! Before anything else it installs the signal handlers of `gse::io::guard`: SIGINT,
//! SIGTERM and SIGHUP remove this run's staging and lock and then end the process
//! with the conventional status; a SIGBUS in a memory-mapped input names the file,
//! removes staging and exits 2.

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches};

/// Restores the default SIGPIPE action so `gse inspect … | head` ends quietly like
/// other Unix tools instead of panicking in `println!` (Rust ignores SIGPIPE).
#[cfg(unix)]
fn reset_sigpipe() {
    // SAFETY: installing the default disposition for one signal, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(not(unix))]
fn reset_sigpipe() {}

/// Fixes glibc's mmap threshold at 4 MiB. By default glibc raises it (up to 32 MiB)
/// each time a large block is freed, after which the workers' 4–32 MiB buffers come
/// from per-thread heaps that fragment and are not returned: a 4B init then peaked at
/// 2.8 GiB of anonymous memory in some runs and 0.5 GiB in others. With a fixed
/// threshold every large buffer is its own mapping, returned when freed.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn bound_malloc() {
    // SAFETY: mallopt before any allocation-heavy work and before threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 4 << 20);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn bound_malloc() {}

fn main() -> ExitCode {
    bound_malloc();
    reset_sigpipe();
    gse::io::guard::install();
    let matches = gse::cli::Cli::command().get_matches();
    let cli = gse::cli::Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    if let Some(verb) = matches.subcommand_name() {
        gse::io::staging::set_verb(verb);
    }
    match gse::commands::run(cli) {
        Ok(gse::commands::Outcome::Ok) => ExitCode::SUCCESS,
        Ok(gse::commands::Outcome::CheckFailed) => ExitCode::from(1),
        Err(err) => {
            eprintln!("error: {err}");
            let mut source = std::error::Error::source(&err);
            while let Some(s) = source {
                eprintln!("  Caused by: {s}");
                source = s.source();
            }
            if let Some(hint) = err.hint() {
                eprintln!("hint: {hint}");
            }
            ExitCode::from(2)
        }
    }
}
