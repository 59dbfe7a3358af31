//! `vlngpt report RUN...`: a Markdown report generated from local-mode run directories
//! (one per seed): per run, the goal-blind evaluation of the pre-trained and the
//! fine-tuned policy with 95 % intervals and the language-blind control; over runs, the
//! mean and range of each figure and the paired difference fine-tuned − pre-trained, with
//! a paired-bootstrap interval over every (run, episode) pair. Nothing in it is typed by
//! hand: `docs/results.md` sections are this command's output.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use vlngpt_common::metrics::{MetricsFile, Summary};
use vlngpt_learner::pretrain::PretrainConfig;
use vlngpt_policy::config::Preset;

use super::compare::metrics_file;
use super::learner::SamplerChoice;
use super::local::LANGUAGE_BLIND;

/// Arguments of `vlngpt report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Local-mode run directories (e.g. `runs/seeds/seed-*`) or pre-training run
    /// directories.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Title of the section.
    #[arg(long, default_value = "Local mode, goal-blind evaluation")]
    pub title: String,
    /// Write the Markdown here (also printed).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A reference run: adds each run's final policy (fine-tuned, else pre-trained) against
    /// the reference's, paired on the same episodes.
    #[arg(long)]
    pub against: Option<PathBuf>,
}

struct Run {
    dir: PathBuf,
    /// A local run's `pretrain/`, reported with its run's settings.
    nested: bool,
    settings: String,
    seed: String,
    pre: Vec<(String, MetricsFile)>,
    fine: Vec<(String, MetricsFile)>,
    blind: Option<MetricsFile>,
    wall: Option<f64>,
    sap: Option<serde_json::Value>,
}

const SPLITS: [&str; 2] = ["val_seen", "val_unseen"];

fn load_run(dir: &Path) -> anyhow::Result<Run> {
    let read_json = |p: PathBuf| -> Option<serde_json::Value> { serde_json::from_slice(&std::fs::read(p).ok()?).ok() };
    if !dir.is_dir() {
        anyhow::bail!("{}: no such run directory", dir.display());
    }
    // a local run's `pretrain/` has no config of its own: its settings are the run's
    // (less the online phase's, which it does not have)
    let nested = dir.file_name().is_some_and(|n| n == "pretrain") && !dir.join("config.json").exists();
    let config = if nested { dir.parent().map(|p| p.join("config.json")) } else { Some(dir.join("config.json")) }
        .and_then(read_json)
        .unwrap_or_default();
    let summary = read_json(dir.join("summary.json"));
    // a local-mode run keeps its pre-training under pretrain/; a pre-training run is one
    let pretrain = if dir.join("pretrain").is_dir() { dir.join("pretrain") } else { dir.to_path_buf() };
    let mut pre = Vec::new();
    let mut fine = Vec::new();
    for split in SPLITS {
        pre.push((split.to_string(), metrics_file(&pretrain, split)?.1));
        if let Ok((_, f)) = metrics_file(&dir.join("online"), split) {
            fine.push((split.to_string(), f));
        }
    }
    let blind = metrics_file(&pretrain.join(LANGUAGE_BLIND), "val_unseen").ok().map(|(_, f)| f);
    let sap = std::fs::read_to_string(pretrain.join("metrics.jsonl"))
        .ok()
        .and_then(|t| {
            t.lines()
                .rev()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .find(|v| v.get("sap_breakdown").is_some())
        })
        .map(|v| v["sap_breakdown"].clone());
    // the settings that tell runs apart, from config.json (local mode or pre-training)
    let pick = |v: &serde_json::Value, keys: &[&str]| -> Vec<String> {
        keys.iter().filter_map(|k| v.get(*k).filter(|x| !x.is_null()).map(|x| format!("{k} {x}"))).collect()
    };
    let mut settings = pick(
        &config,
        &[
            "preset",
            "train_paths",
            "pretrain_iterations",
            "pretrain_batch_size",
            "windows",
            "perturbed_fraction",
            "encoder",
            "observation_embedding",
        ],
    );
    settings.extend(pick(&config["identity"], &["encoder"]));
    settings.extend(pick(&config["policy"], &["observation_embedding"]));
    settings.extend(pick(
        &config["train"],
        &["iterations", "lr", "batch_size", "windows", "perturbed_fraction", "dropout", "feature_dropout"],
    ));
    // settings added later, shown where a run departs from their default
    let default_train = serde_json::to_value(PretrainConfig::for_preset(Preset::Small)).unwrap_or_default();
    // (top level in a local run's configuration, under "train" in a pre-training run's)
    for k in [
        "label_smoothing",
        "first_step_weight",
        "progress_weight",
        "weight_decay",
        "perturbed_relabel",
        "perturbed_labels",
        "perturb_noise",
        "perturbed_rollouts",
        "length_groups",
        "clause_attention",
        "clause_match",
    ] {
        for v in [&config, &config["train"]] {
            if v.get(k).is_some_and(|x| *x != default_train[k]) {
                settings.extend(pick(v, &[k]));
            }
        }
    }
    settings.extend(
        pick(
            if nested { &serde_json::Value::Null } else { &config["online"] },
            &["iterations", "lr", "odt_weight", "teacher_weight", "demo_share", "temperature_lr", "relabel"],
        )
        .into_iter()
        .map(|s| format!("online {s}")),
    );
    // a local run's replay sampler, where it departs from the default (runs written before
    // it was recorded show none; its pre-training alone has none)
    if !nested
        && config
            .get("sampler")
            .is_some_and(|v| *v != serde_json::to_value(SamplerChoice::default()).unwrap_or_default())
    {
        settings.extend(pick(&config, &["sampler"]).into_iter().map(|s| format!("online {s}")));
    }
    if let Some(n) =
        read_json(pretrain.join("val_unseen_preds.metrics.json")).and_then(|v| v["summary"]["episodes"].as_u64())
    {
        settings.push(format!("{n} val_unseen episodes"));
    }
    Ok(Run {
        dir: dir.to_path_buf(),
        nested,
        settings: settings.join(", "),
        seed: config["seed"]
            .as_u64()
            .or_else(|| config["train"]["seed"].as_u64())
            .map_or_else(|| "?".into(), |s| s.to_string()),
        pre,
        fine,
        blind,
        wall: summary.as_ref().and_then(|s| s["wall_seconds"].as_f64().or_else(|| s["train_seconds"].as_f64())),
        sap,
    })
}

fn ci(s: &Summary) -> String {
    format!("{:.1} [{:.1}, {:.1}]", s.sr, s.sr_ci[0], s.sr_ci[1])
}

fn mean_range(values: &[f64]) -> String {
    if values.is_empty() {
        return "–".into();
    }
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    format!("{mean:.1} ({lo:.1}–{hi:.1})")
}

impl Run {
    /// The pre-trained policy's evaluation of `split`.
    fn pre(&self, split: &str) -> Option<&MetricsFile> {
        self.pre.iter().find(|(s, _)| s == split).map(|(_, f)| f)
    }

    /// The fine-tuned policy's evaluation of `split`.
    fn fine(&self, split: &str) -> Option<&MetricsFile> {
        self.fine.iter().find(|(s, _)| s == split).map(|(_, f)| f)
    }

    /// The final policy's evaluation of `split`: fine-tuned when there is one.
    fn last(&self, split: &str) -> Option<&MetricsFile> {
        self.fine(split).or_else(|| self.pre(split))
    }

    /// The run directory's name; a local run's `pretrain/` is named with its run's.
    fn name(&self) -> String {
        let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        match self.dir.parent() {
            Some(parent) if self.nested => format!("{}/pretrain", name(parent)),
            _ => name(&self.dir),
        }
    }
}

/// Each run's final policy against the reference's, paired per split.
fn render_against(md: &mut String, reference: &Run, runs: &[Run]) -> anyhow::Result<()> {
    writeln!(md, "\nAgainst `{}` (final policies, paired on the same episodes):\n", reference.dir.display())?;
    writeln!(md, "| run | split | SR | reference SR | difference (95% CI) | p |")?;
    writeln!(md, "|---|---|---|---|---|---|")?;
    for r in runs {
        for split in SPLITS {
            let (Some(a), Some(b)) = (reference.last(split), r.last(split)) else { continue };
            match vlngpt_common::metrics::paired_comparison(a, b) {
                Ok(rows) => {
                    let d = rows.iter().find(|(n, _)| *n == "SR").map(|(_, d)| *d).context("SR compared")?;
                    writeln!(
                        md,
                        "| {} | {split} | {:.1} | {:.1} | {:+.1} [{:+.1}, {:+.1}] | {:.3} |",
                        r.name(),
                        d.mean_b,
                        d.mean_a,
                        d.difference,
                        d.ci[0],
                        d.ci[1],
                        d.p_value
                    )?;
                }
                Err(why) => writeln!(md, "| {} | {split} | – | – | not comparable: {why} | – |", r.name())?,
            }
        }
    }
    Ok(())
}

/// The report of `runs` as Markdown.
fn render(title: &str, runs: &[Run]) -> anyhow::Result<String> {
    let mut md = String::new();
    writeln!(md, "## {title}\n")?;
    writeln!(
        md,
        "Generated by `vlngpt report {}`. Greedy rollouts, goal-blind (the policy's inputs never depend on the \
         goal); SR with 95 % Wilson intervals over episodes; OSR − SR is the gap between passing the goal and \
         stopping there.\n",
        runs.iter().map(|r| r.dir.display().to_string()).collect::<Vec<_>>().join(" ")
    )?;
    for r in runs {
        writeln!(md, "- `{}`: {}", r.dir.display(), if r.settings.is_empty() { "–" } else { &r.settings })?;
    }
    writeln!(md)?;
    writeln!(
        md,
        "| run (seed) | split | SR pre-trained | OSR − SR | SPL | SR fine-tuned | SPL | fine − pre (95% CI) |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|---|")?;
    for r in runs {
        for (split, pre) in &r.pre {
            let fine = r.fine(split);
            let diff = match fine {
                Some(f) => match vlngpt_common::metrics::paired_comparison(pre, f) {
                    Ok(rows) => {
                        let d = rows.iter().find(|(n, _)| *n == "SR").map(|(_, d)| *d).context("SR compared")?;
                        format!("{:+.1} [{:+.1}, {:+.1}]", d.difference, d.ci[0], d.ci[1])
                    }
                    Err(why) => format!("not comparable: {why}"),
                },
                None => "–".into(),
            };
            writeln!(
                md,
                "| {} ({}) | {split} | {} | {:.1} | {:.1} | {} | {} | {diff} |",
                r.name(),
                r.seed,
                ci(&pre.summary),
                pre.summary.osr - pre.summary.sr,
                pre.summary.spl,
                fine.map_or("–".into(), |f| ci(&f.summary)),
                fine.map_or("–".into(), |f| format!("{:.1}", f.summary.spl)),
            )?;
        }
    }
    writeln!(md)?;
    writeln!(md, "Over {} run(s): mean (range).\n", runs.len())?;
    writeln!(md, "Pooled: per episode, success averaged over the runs, then a paired bootstrap over episodes.\n")?;
    writeln!(md, "| split | SR pre-trained | OSR − SR | SPL pre-trained | SR fine-tuned | SR language-blind | pooled fine − pre (95% CI, p) |")?;
    writeln!(md, "|---|---|---|---|---|---|---|")?;
    for split in SPLITS {
        let pre: Vec<&MetricsFile> = runs.iter().filter_map(|r| r.pre(split)).collect();
        let fine: Vec<&MetricsFile> = runs.iter().filter_map(|r| r.fine(split)).collect();
        let blind: Vec<f64> = if split == "val_unseen" {
            runs.iter().filter_map(|r| r.blind.as_ref().map(|b| b.summary.sr)).collect()
        } else {
            Vec::new()
        };
        // per episode, the success of each policy averaged over the runs that have both
        // (they must share episodes: the episode is the unit the bootstrap resamples)
        let paired: Vec<(&Run, (&MetricsFile, &MetricsFile))> =
            runs.iter().filter_map(|r| Some((r, (r.pre(split)?, r.fine(split)?)))).collect();
        let pairs: Vec<(&MetricsFile, &MetricsFile)> = paired.iter().map(|&(_, p)| p).collect();
        let pooled = if pairs.is_empty() {
            "–".into()
        } else {
            match vlngpt_common::metrics::pooled_comparison(&pairs) {
                Ok(rows) => {
                    let d = rows.iter().find(|(n, _)| *n == "SR").map(|(_, d)| *d).context("SR compared")?;
                    format!("{:+.1} [{:+.1}, {:+.1}], p = {:.3}", d.difference, d.ci[0], d.ci[1], d.p_value)
                }
                Err(why) => format!(
                    "not comparable: {why} (pairs in the order {})",
                    paired.iter().map(|(r, _)| r.name()).collect::<Vec<_>>().join(", ")
                ),
            }
        };
        writeln!(
            md,
            "| {split} | {} | {} | {} | {} | {} | {pooled} |",
            mean_range(&pre.iter().map(|f| f.summary.sr).collect::<Vec<_>>()),
            mean_range(&pre.iter().map(|f| f.summary.osr - f.summary.sr).collect::<Vec<_>>()),
            mean_range(&pre.iter().map(|f| f.summary.spl).collect::<Vec<_>>()),
            mean_range(&fine.iter().map(|f| f.summary.sr).collect::<Vec<_>>()),
            mean_range(&blind),
        )?;
    }
    let walls: Vec<f64> = runs.iter().filter_map(|r| r.wall).collect();
    if !walls.is_empty() {
        writeln!(md, "\nWall time per run: {} s.", mean_range(&walls))?;
    }
    let saps: Vec<&serde_json::Value> = runs.iter().filter_map(|r| r.sap.as_ref()).collect();
    if !saps.is_empty() {
        writeln!(md, "\nTeacher-forced SAP accuracy at the end of pre-training, mean over runs (%):\n")?;
        writeln!(md, "| split | all | STOP steps | move steps | by step index 0, 1, 2, … |")?;
        writeln!(md, "|---|---|---|---|---|")?;
        for split in ["train", "val_seen", "val_unseen"] {
            let col = |key: &str| -> Vec<f64> { saps.iter().filter_map(|s| s[split][key].as_f64()).collect() };
            let (all, stop, moves) = (col("all"), col("stop"), col("moves"));
            if all.is_empty() {
                continue;
            }
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
            let steps = saps.iter().filter_map(|s| s[split]["by_step"].as_array().cloned()).fold(
                Vec::<Vec<f64>>::new(),
                |mut acc, row| {
                    for (i, v) in row.iter().enumerate() {
                        if acc.len() <= i {
                            acc.push(Vec::new());
                        }
                        if let Some(v) = v.as_f64() {
                            acc[i].push(v);
                        }
                    }
                    acc
                },
            );
            writeln!(
                md,
                "| {split} | {:.1} | {:.1} | {:.1} | {} |",
                mean(&all),
                mean(&stop),
                mean(&moves),
                steps.iter().map(|v| format!("{:.0}", mean(v))).collect::<Vec<_>>().join(", ")
            )?;
        }
    }
    Ok(md)
}

/// Runs the command.
pub fn run(args: &ReportArgs) -> anyhow::Result<ExitCode> {
    let runs = args.runs.iter().map(|d| load_run(d)).collect::<anyhow::Result<Vec<_>>>()?;
    let mut md = render(&args.title, &runs)?;
    if let Some(reference) = &args.against {
        render_against(&mut md, &load_run(reference)?, &runs)?;
    }
    print!("{md}");
    if let Some(out) = &args.out {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        }
        std::fs::write(out, &md).with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}
