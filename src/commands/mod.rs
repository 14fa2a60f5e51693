//! One module per verb, holding only orchestration: resolve what the user typed
//! into a plan, run the library, print the report.

use crate::cli::{Cli, Command, GlobalArgs, OutputFormat};
use crate::util::progress::Reporter;

pub mod budget;
pub mod forward;
pub mod init;
pub mod inspect;
pub mod merge;
pub mod synth;
pub mod train;
pub mod verify;

/// How a successful run ended: the verb worked, or a check it ran failed (exit 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Ok,
    CheckFailed,
}

/// Settings every verb shares, resolved from the global flags.
#[derive(Debug, Clone, Copy)]
pub struct Context {
    pub threads: usize,
    pub seed: u64,
    pub json: bool,
    pub reporter: Reporter,
}

impl Context {
    pub fn from_global(g: &GlobalArgs) -> Self {
        let json = g.output_format == OutputFormat::Json;
        let threads = g.threads.filter(|&t| t > 0).unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        });
        Context {
            threads,
            seed: g.seed,
            json,
            reporter: Reporter::new(g.quiet, g.verbose, g.no_progress, json),
        }
    }
}

pub fn run(cli: Cli) -> crate::Result<Outcome> {
    let ctx = Context::from_global(&cli.global);
    match cli.command {
        Command::Inspect(a) => inspect::run(&ctx, a),
        Command::Synth(a) => synth::run(&ctx, a),
        Command::Budget(a) => budget::run(&ctx, a),
        Command::Init(a) => init::run(&ctx, a),
        Command::Verify(a) => verify::run(&ctx, a),
        Command::Merge(a) => merge::run(&ctx, a),
        Command::Forward(a) => forward::run(&ctx, a),
        Command::Train(a) => train::run(&ctx, a),
    }
}

/// Prints a JSON report (pretty, newline-terminated) on stdout.
pub fn print_json(v: &serde_json::Value) {
    println!("{}", serde_json::to_string_pretty(v).unwrap_or_default());
}

/// `1234567` → `1,234,567`.
pub fn thousands(n: u64) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// Bytes in SI units (GB = 10⁹), as model cards state sizes.
pub fn human_bytes(n: u64) -> String {
    let f = n as f64;
    if f >= 1e9 {
        format!("{:.2} GB", f / 1e9)
    } else if f >= 1e6 {
        format!("{:.2} MB", f / 1e6)
    } else if f >= 1e3 {
        format!("{:.1} kB", f / 1e3)
    } else {
        format!("{n} B")
    }
}
