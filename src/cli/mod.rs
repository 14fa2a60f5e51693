//! The command line: what the user typed (`args`, the clap definitions; doc comments
//! are the help text) and what it means ([`settings`]: every flag resolved into the
//! plain values the library takes, with the checks clap cannot express). Verbs in
//! `commands` only orchestrate.
mod args;
pub mod settings;
#[cfg(test)]
mod walkthrough;

pub use args::*;
