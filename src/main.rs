//! The `gse` binary: parse arguments, call the library, map the outcome to an exit
//! code (0 ok, 1 a check failed, 2 usage, I/O or internal error).

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = gse::cli::Cli::parse();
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
