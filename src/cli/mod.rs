//! The command-line interface: one module per subcommand.

mod bench;
mod collect;
mod common;
mod demo;
mod devices;
mod eval;
mod explain;
mod infer;
mod init;
mod inspect;
mod per_kernel;
mod realtime;
mod recording;
mod replay;
mod report;
mod run;
mod shipped;
mod sim_hand;
mod verify;

use clap::{Parser, Subcommand};

/// autograsp: biosignal-free prosthetic hand control. Runs the decoder of a
/// visual-tactile-motor VAE (ResNet-18 + central-aware Mamba) on one
/// wrist-camera frame and the proprioception history, and predicts the next
/// joint targets of a PSYONIC Ability Hand.
#[derive(Debug, Parser)]
#[command(name = "autograsp", version, about, long_about = None, propagate_version = true,
          after_help = crate::exit::EXIT_CODES_HELP)]
pub struct Cli {
    /// Log debug messages (or set AUTOGRASP_LOG, e.g. AUTOGRASP_LOG=debug).
    #[arg(long, short, global = true)]
    pub verbose: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    Infer(infer::InferArgs),
    Inspect(inspect::InspectArgs),
    Init(init::InitArgs),
    Bench(bench::BenchArgs),
    #[command(after_help = crate::exit::EXIT_CODES_HELP)]
    Demo(demo::DemoArgs),
    #[command(after_help = crate::exit::EXIT_CODES_HELP)]
    Run(run::RunArgs),
    SimHand(sim_hand::SimHandArgs),
    Devices(devices::DevicesArgs),
    Verify(verify::VerifyArgs),
    Report(report::ReportArgs),
    Replay(replay::ReplayArgs),
    #[command(after_help = crate::exit::EXIT_CODES_HELP)]
    Collect(collect::CollectArgs),
    Eval(eval::EvalArgs),
}

/// Run the parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Infer(a) => infer::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::Init(a) => init::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Run(a) => run::run(a),
        Command::SimHand(a) => sim_hand::run(a),
        Command::Devices(a) => devices::run(a),
        Command::Verify(a) => verify::run(a),
        Command::Report(a) => report::run(a),
        Command::Replay(a) => replay::run(a),
        Command::Collect(a) => collect::run(a),
        Command::Eval(a) => eval::run(a),
    }
}
