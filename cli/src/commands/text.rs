//! `vlngpt text embed`: prints instruction embeddings as JSON.

use std::process::ExitCode;

use clap::{Args, Subcommand};

use super::encoder::EncoderArgs;

/// Text subcommands.
#[derive(Debug, Subcommand)]
pub enum TextCommand {
    /// Embed sentences and print `{"encoder", "dim", "embeddings": [[..], ..]}`.
    Embed(EmbedArgs),
}

/// Arguments of `vlngpt text embed`.
#[derive(Debug, Args)]
pub struct EmbedArgs {
    /// The encoder.
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Sentences to embed.
    #[arg(required = true)]
    pub sentences: Vec<String>,
}

/// Runs a text subcommand.
pub fn run(command: TextCommand) -> anyhow::Result<ExitCode> {
    match command {
        TextCommand::Embed(args) => {
            let encoder = args.encoder.build()?;
            let texts: Vec<&str> = args.sentences.iter().map(String::as_str).collect();
            let embeddings = encoder.embed(&texts)?;
            let out =
                serde_json::json!({ "encoder": encoder.identity(), "dim": encoder.dim(), "embeddings": embeddings });
            println!("{out}");
            Ok(ExitCode::SUCCESS)
        }
    }
}
