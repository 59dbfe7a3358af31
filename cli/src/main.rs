//! The `vlngpt` command line: parse arguments, set up logging, run the subcommand.

mod commands;

use clap::Parser;

fn main() -> std::process::ExitCode {
    exit_quietly_on_broken_pipe();
    let cli = commands::Cli::parse();
    vlngpt_replay::cli::init_logging(&cli.log_level, cli.log_format);
    match commands::run(cli) {
        Ok(code) => code,
        Err(error) if is_broken_pipe(&error) => std::process::ExitCode::from(BROKEN_PIPE_STATUS),
        Err(error) => {
            eprintln!("error: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// The shell's status for a process ended by SIGPIPE (128 + 13).
const BROKEN_PIPE_STATUS: u8 = 141;

/// `vlngpt replay ls | head` closes stdout early. Rust ignores SIGPIPE, so the next
/// `println!` panics; end instead the way other command-line tools do, silently with the
/// shell's broken-pipe status. Every other panic keeps the default report.
fn exit_quietly_on_broken_pipe() {
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or_default();
        if message.starts_with("failed printing to stdout") && message.contains("Broken pipe") {
            std::process::exit(BROKEN_PIPE_STATUS.into());
        }
        default_hook(info);
    }));
}

/// Whether a command failed only because its reader went away (explicit writes, as in
/// `replay dump`, report the closed pipe as an error instead of panicking).
fn is_broken_pipe(error: &anyhow::Error) -> bool {
    error
        .chain()
        .any(|cause| cause.downcast_ref::<std::io::Error>().is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe))
}
