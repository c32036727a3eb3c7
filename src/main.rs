//! `autograsp`: run the VTM-VAE decoder that drives a prosthetic hand, inspect
//! and create checkpoints, and benchmark the engine.
//!
//! Every error is reported once, here, as a single line on stderr (the
//! error and each of its causes, joined by ": "), and the process exits
//! with code 2. A panic is reported as one line and exit code 70, after the
//! hand is commanded open (see `exit.rs` for every exit code and signal).

mod cli;
mod exit;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Parser;
use clap::error::ErrorKind;

fn main() -> ExitCode {
    exit::install_panic_hook();
    let args = match cli::Cli::try_parse() {
        Ok(args) => args,
        Err(e) => return usage_error(e),
    };
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("AUTOGRASP_LOG").unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new(if args.verbose { "debug" } else { "info" })
            }),
        )
        .with_target(false)
        .init();
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            let chain: Vec<String> = err.chain().map(|e| e.to_string()).collect();
            eprintln!("error: {}", chain.join(": "));
            ExitCode::from(exit::EXIT_ERROR)
        }
    }
}

/// `--help` and `--version` print as clap renders them; a usage error is
/// one line (clap's first, `error: …`) and exit code 2, like every other
/// error.
fn usage_error(e: clap::Error) -> ExitCode {
    match e.kind() {
        ErrorKind::DisplayHelp
        | ErrorKind::DisplayVersion
        | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => e.exit(),
        _ => {
            let rendered = e.render().to_string();
            let first = rendered
                .lines()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("error: invalid command line");
            eprintln!("{first} (see --help)");
            ExitCode::from(exit::EXIT_ERROR)
        }
    }
}
