//! `autograsp`: run the VTM-VAE decoder that drives a prosthetic hand, inspect
//! and create checkpoints, and benchmark the engine.
//!
//! Every error is reported once, here, as a single line on stderr (the
//! error and each of its causes, joined by ": "), and the process exits
//! with code 2. A panic is reported as one line and exit code 70, after the
//! hand is commanded open (see `exit.rs` for every exit code and signal).

mod cli;
mod exit;
mod headless;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Parser;
use clap::error::ErrorKind;

fn main() -> ExitCode {
    // First, while this is the only thread (it sets an environment variable).
    headless::set_runtime_dir();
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
    let result = cli::run(args);
    // A deliberate exit: the watchdog ends quietly (a run that could not
    // open the hand has already asked it to try, in `exit::after_run`).
    exit::disarm_watchdog();
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // An exit code of the table in exit.rs, with its own line.
        Err(err) if err.downcast_ref::<exit::Exit>().is_some() => {
            let e = err.downcast_ref::<exit::Exit>().expect("checked above");
            if let Some(m) = &e.message {
                eprintln!("{}", autograsp_loaders::escape_controls(m));
            }
            ExitCode::from(e.code)
        }
        Err(err) => {
            let chain = autograsp_loaders::error_chain(err.as_ref());
            // One line whatever a path or a key holds.
            eprintln!("error: {}", autograsp_loaders::escape_controls(&chain));
            ExitCode::from(exit::EXIT_ERROR)
        }
    }
}

/// `--help` and `--version` print as clap renders them; a usage error is
/// one line and exit code 2, like every other error.
fn usage_error(e: clap::Error) -> ExitCode {
    match e.kind() {
        ErrorKind::DisplayHelp
        | ErrorKind::DisplayVersion
        | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => e.exit(),
        _ => {
            eprintln!("{} (see --help)", usage_line(&e.render().to_string()));
            ExitCode::from(exit::EXIT_ERROR)
        }
    }
}

/// Clap's rendered usage error as one line: its first paragraph (the
/// `error: …` line and the lines under it up to the first blank one, such
/// as the list of missing required arguments), joined by spaces, with
/// control characters from the command line escaped.
fn usage_line(rendered: &str) -> String {
    let paragraph: Vec<&str> = rendered
        .lines()
        .skip_while(|l| l.trim().is_empty())
        .take_while(|l| !l.trim().is_empty())
        .map(str::trim)
        .collect();
    if paragraph.is_empty() {
        return "error: invalid command line".to_string();
    }
    autograsp_loaders::escape_controls(&paragraph.join(" "))
}
