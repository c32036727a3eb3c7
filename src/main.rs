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

fn main() -> ExitCode {
    exit::install_panic_hook();
    let args = cli::Cli::parse();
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
