//! `vlngpt export`: writes a checkpoint's policy as a portable bundle (safetensors with HF
//! GPT-2 names, config JSON, a description of every tensor and a PyTorch forward pass).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, ValueEnum};
use vlngpt_learner::export::{export_checkpoint, ExportDtype};

/// Weight precision.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum DtypeChoice {
    /// 32-bit floats: the trained weights exactly.
    F32,
    /// 16-bit floats: half the size.
    F16,
}

/// Arguments of `vlngpt export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Checkpoint directory (or a run directory: its latest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Bundle directory to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Weight precision.
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: DtypeChoice,
}

/// Runs the command.
pub fn run(args: &ExportArgs) -> anyhow::Result<ExitCode> {
    let dir = vlngpt_learner::pretrain::latest_checkpoint(&args.checkpoint).unwrap_or_else(|| args.checkpoint.clone());
    let dtype = match args.dtype {
        DtypeChoice::F32 => ExportDtype::F32,
        DtypeChoice::F16 => ExportDtype::F16,
    };
    let summary = export_checkpoint(&dir, &args.out, dtype)
        .with_context(|| format!("exporting {} to {}", dir.display(), args.out.display()))?;
    println!(
        "exported {} ({} tensors, {} parameters, {:.1} MB of weights) to {}",
        dir.display(),
        summary.tensors,
        summary.parameters,
        summary.weight_bytes as f64 / 1e6,
        summary.dir.display()
    );
    println!("files: model.safetensors, config.json, tensors.json, vlngpt_policy.py");
    Ok(ExitCode::SUCCESS)
}
