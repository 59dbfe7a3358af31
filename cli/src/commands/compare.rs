//! `vlngpt compare A B [--split S]`: the paired difference B − A of two evaluations on the
//! same episodes, per metric, with a 95 % paired-bootstrap interval and a p-value. A and B
//! are metrics files (`<split>_preds.metrics.json`) or directories holding one for the
//! split (an eval output, a pre-training run, a learner's run directory, a local run's
//! `pretrain/` or `online/`). Evaluations of different splits, data or episode sets are
//! refused, naming the difference.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Args;
use vlngpt_common::metrics::{paired_comparison, MetricsFile};

use super::write_json;

/// Arguments of `vlngpt compare`.
#[derive(Debug, Args)]
pub struct CompareArgs {
    /// The reference evaluation (file or directory).
    pub a: PathBuf,
    /// The evaluation compared with it.
    pub b: PathBuf,
    /// Split: finds the metrics file in a directory (default val_unseen) and, when given,
    /// must be the split of a file named directly.
    #[arg(long)]
    pub split: Option<String>,
    /// Also write the comparison as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// The metrics file of `split` at `path`: the file itself, or the one a directory holds
/// (also inside a local run's `online/`).
pub fn metrics_file(path: &Path, split: &str) -> anyhow::Result<(PathBuf, MetricsFile)> {
    let name = format!("{split}_preds.metrics.json");
    let file = if path.is_file() {
        path.to_path_buf()
    } else if path.is_dir() {
        let candidates = [path.join(&name), path.join("online").join(&name)];
        match candidates.iter().find(|p| p.is_file()) {
            Some(p) => p.clone(),
            None => bail!(
                "{} holds no evaluation of split {split} (looked for {})",
                path.display(),
                candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" and ")
            ),
        }
    } else {
        bail!("{}: no such file or directory", path.display());
    };
    let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
    let parsed: MetricsFile = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a metrics file (split, summary, episodes)", file.display()))?;
    Ok((file, parsed))
}

/// Runs the command.
pub fn run(args: &CompareArgs) -> anyhow::Result<ExitCode> {
    let split = args.split.as_deref().unwrap_or("val_unseen");
    let (path_a, a) = metrics_file(&args.a, split)?;
    let (path_b, b) = metrics_file(&args.b, split)?;
    if let Some(wanted) = &args.split {
        for (path, file) in [(&path_a, &a), (&path_b, &b)] {
            if &file.split != wanted {
                bail!("{} evaluates split {}, not {wanted}", path.display(), file.split);
            }
        }
    }
    let rows = paired_comparison(&a, &b)
        .map_err(|why| anyhow::anyhow!("cannot compare {} with {}: {why}", path_a.display(), path_b.display()))?;
    println!("A: {}", path_a.display());
    println!("B: {}", path_b.display());
    println!("split {}, {} episodes paired; B − A with 95 % paired-bootstrap CI", a.split, a.episodes.len());
    println!("{:<6} {:>9} {:>9} {:>9} {:>20} {:>8}", "metric", "A", "B", "B − A", "95% CI", "p");
    for (name, d) in &rows {
        println!(
            "{:<6} {:>9.2} {:>9.2} {:>+9.2} {:>20} {:>8.4}",
            name,
            d.mean_a,
            d.mean_b,
            d.difference,
            format!("[{:+.2}, {:+.2}]", d.ci[0], d.ci[1]),
            d.p_value
        );
    }
    if let Some(out) = &args.json {
        let value = serde_json::json!({
            "a": path_a, "b": path_b, "split": a.split, "episodes": a.episodes.len(),
            "metrics": rows.iter().map(|(n, d)| (n.to_string(), serde_json::to_value(d).unwrap_or_default()))
                .collect::<serde_json::Map<_, _>>(),
        });
        write_json(out, &value)?;
    }
    Ok(ExitCode::SUCCESS)
}
