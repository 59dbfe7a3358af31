//! `vlngpt-replay`: one replay shard, the same as `vlngpt replay serve`, in a binary that
//! does not link libtorch (a replay pod's image needs no multi-GB runtime);
//! `vlngpt-replay verify --dir D` is `vlngpt replay verify`.

use std::process::ExitCode;

use clap::Parser;

/// Serve a vlngpt replay shard (gRPC, health, /metrics).
#[derive(Debug, Parser)]
#[command(name = "vlngpt-replay", version, args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct Cli {
    /// Log filter (tracing syntax), as `vlngpt --log-level`; RUST_LOG overrides it.
    #[arg(long, global = true, default_value = "info")]
    log_level: String,
    /// Log lines as text (coloured only on a terminal, never with NO_COLOR) or JSON.
    #[arg(long, global = true, value_enum, default_value_t, env = "VLNGPT_LOG_FORMAT")]
    log_format: vlngpt_replay::cli::LogFormat,
    /// Serve (the default) or check a segment directory.
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: vlngpt_replay::cli::ServeArgs,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Check a shard's segment directory offline, as its recovery would read it (exit 1
    /// when something is damaged, missing or stray).
    Verify(vlngpt_replay::cli::VerifyArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    vlngpt_replay::cli::init_logging(&cli.log_level, cli.log_format);
    let result = match &cli.command {
        Some(Command::Verify(args)) => vlngpt_replay::cli::verify(args)
            .map(|clean| if clean { ExitCode::SUCCESS } else { ExitCode::from(1) })
            .map_err(|e| format!("reading {}: {e}", args.dir.display())),
        None => vlngpt_replay::cli::serve(&cli.serve).map(|()| ExitCode::SUCCESS).map_err(|e| e.to_string()),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
