//! `vlngpt compare A B [--split S]`: the paired difference B − A of two evaluations on the
//! same episodes, per metric, with a 95 % paired-bootstrap interval and a p-value. A and B
//! are metrics files (`<split>_preds.metrics.json`) or directories holding one for the
//! split (an eval output, a pre-training run, a learner's run directory, a local run's
//! `pretrain/` or `online/`). Evaluations of different splits, data or episode sets are
//! refused, naming the difference. `vlngpt compare A1 B1 A2 B2 …` pools several pairs (one
//! per seed, say) over the same episodes: per episode, each side's figure averaged over the
//! pairs, then one paired bootstrap, so the interval is that of the mean difference.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Args;
use vlngpt_common::metrics::{pooled_comparison, MetricsFile};

use super::write_json;

/// Arguments of `vlngpt compare`.
#[derive(Debug, Args)]
pub struct CompareArgs {
    /// A B: the reference evaluation and the one compared with it (files or directories);
    /// further pairs A2 B2 … (one per seed, say), all of the same episodes, are pooled.
    #[arg(num_args = 1.., required = true, value_names = ["A", "B"])]
    pub runs: Vec<PathBuf>,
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
    if !args.runs.len().is_multiple_of(2) {
        bail!(
            "compare takes pairs A B (A2 B2 …): {} paths given, the last ({}) has no partner",
            args.runs.len(),
            args.runs[args.runs.len() - 1].display()
        );
    }
    let mut files = Vec::with_capacity(args.runs.len());
    for path in &args.runs {
        let (file, parsed) = metrics_file(path, split)?;
        if let Some(wanted) = &args.split {
            if &parsed.split != wanted {
                bail!("{} evaluates split {}, not {wanted}", file.display(), parsed.split);
            }
        }
        files.push((file, parsed));
    }
    let pairs: Vec<(&MetricsFile, &MetricsFile)> = files.chunks(2).map(|p| (&p[0].1, &p[1].1)).collect();
    let shown = |k: usize| format!("{} with {}", files[2 * k].0.display(), files[2 * k + 1].0.display());
    let rows = pooled_comparison(&pairs).map_err(|why| match pairs.len() {
        1 => anyhow::anyhow!("cannot compare {}: {why}", shown(0)),
        _ => anyhow::anyhow!("cannot pool {}: {why}", (0..pairs.len()).map(shown).collect::<Vec<_>>().join("; ")),
    })?;
    let (path_a, a) = (&files[0].0, &files[0].1);
    let path_b = &files[1].0;
    println!("A: {}", path_a.display());
    println!("B: {}", path_b.display());
    for k in 1..pairs.len() {
        println!("pair {}: A {}, B {}", k + 1, files[2 * k].0.display(), files[2 * k + 1].0.display());
    }
    if pairs.len() > 1 {
        println!(
            "split {}, {} episodes paired, {} pairs pooled (per episode, each side averaged over the pairs); \
             B − A with 95 % paired-bootstrap CI",
            a.split,
            a.episodes.len(),
            pairs.len()
        );
    } else {
        println!("split {}, {} episodes paired; B − A with 95 % paired-bootstrap CI", a.split, a.episodes.len());
    }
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
            "pairs": files.chunks(2).map(|p| [&p[0].0, &p[1].0]).collect::<Vec<_>>(),
            "metrics": rows.iter().map(|(n, d)| (n.to_string(), serde_json::to_value(d).unwrap_or_default()))
                .collect::<serde_json::Map<_, _>>(),
        });
        write_json(out, &value)?;
    }
    Ok(ExitCode::SUCCESS)
}
