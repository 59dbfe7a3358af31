//! `vlngpt-replay`: one replay shard, the same as `vlngpt replay serve`, in a binary that
//! does not link libtorch (a replay pod's image needs no multi-GB runtime).

use std::process::ExitCode;

use clap::Parser;

/// Serve a vlngpt replay shard (gRPC, health, /metrics).
#[derive(Debug, Parser)]
#[command(name = "vlngpt-replay", version)]
struct Cli {
    /// Log filter (tracing syntax), as `vlngpt --log-level`; RUST_LOG overrides it.
    #[arg(long, default_value = "info")]
    log_level: String,
    #[command(flatten)]
    serve: vlngpt_replay::cli::ServeArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(cli.log_level.as_str()));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    match vlngpt_replay::cli::serve(&cli.serve) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
