//! Learning curves of a run directory: `metrics.jsonl` drawn as `learning_curves.png` and
//! `.svg` (training loss with its bias-corrected moving average; SAP accuracy on train and
//! per validation split).

use std::collections::BTreeMap;
use std::path::Path;

use vlngpt_common::plot::{draw_charts, LineChart};

use crate::error::{Error, Result};

/// Reads `metrics.jsonl` and draws the curves next to it.
pub fn plot_learning_curves(run_dir: &Path) -> Result<()> {
    let path = run_dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
    let mut loss = Vec::new();
    let mut smoothed = Vec::new();
    let mut sap: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    let mut ema = vlngpt_common::stats::Ema::new(0.98);
    for (i, line) in text.lines().enumerate() {
        let value: serde_json::Value = serde_json::from_str(line)
            .map_err(|e| Error::Config(format!("{}: line {}: {e}", path.display(), i + 1)))?;
        let Some(step) = value["step"].as_f64() else { continue };
        if let Some(l) = value["loss"].as_f64() {
            loss.push((step, l));
            smoothed.push((step, ema.update(l)));
        }
        if let Some(acc) = value["sap_accuracy"].as_object() {
            for (split, a) in acc {
                if let Some(a) = a.as_f64() {
                    sap.entry(split.clone()).or_default().push((step, a));
                }
            }
        }
    }
    let charts = [
        LineChart {
            title: "SAP pre-training loss".into(),
            x_label: "step".into(),
            y_label: "cross-entropy".into(),
            series: vec![("loss".into(), loss), ("moving average".into(), smoothed)],
            bands: Vec::new(),
        },
        LineChart {
            title: "SAP accuracy".into(),
            x_label: "step".into(),
            y_label: "accuracy (%)".into(),
            series: sap.into_iter().collect(),
            bands: Vec::new(),
        },
    ];
    for ext in ["png", "svg"] {
        draw_charts(&run_dir.join(format!("learning_curves.{ext}")), &charts)?;
    }
    Ok(())
}

/// Reads an online run's `metrics.jsonl` and `eval.jsonl` and draws
/// `online_curves.png`/`.svg`: loss, entropy against its target and λ, policy lag, and SR
/// per evaluation split.
pub fn plot_online_curves(run_dir: &Path) -> Result<()> {
    let read = |name: &str| -> Result<Vec<serde_json::Value>> {
        let path = run_dir.join(name);
        if !path.exists() {
            return Ok(Vec::new());
        }
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        text.lines()
            .enumerate()
            .map(|(i, l)| {
                serde_json::from_str(l).map_err(|e| Error::Config(format!("{}: line {}: {e}", path.display(), i + 1)))
            })
            .collect()
    };
    let series = |rows: &[serde_json::Value], key: &str| -> Vec<(f64, f64)> {
        rows.iter().filter_map(|r| Some((r["step"].as_f64()?, r[key].as_f64()?))).collect()
    };
    let train = read("metrics.jsonl")?;
    let evals = read("eval.jsonl")?;
    type Points = Vec<(f64, f64)>;
    type Interval = Vec<(f64, f64, f64)>;
    let mut sr: BTreeMap<String, (Points, Interval)> = BTreeMap::new();
    // the periodic evaluations (the same episodes each time); older files have no flag
    for e in evals.iter().filter(|e| e["periodic"].as_bool().unwrap_or(true)) {
        if let (Some(step), Some(split), Some(v)) =
            (e["step"].as_f64(), e["split"].as_str(), e["summary"]["sr"].as_f64())
        {
            let entry = sr.entry(split.to_string()).or_default();
            entry.0.push((step, v));
            if let (Some(lo), Some(hi)) = (e["summary"]["sr_ci"][0].as_f64(), e["summary"]["sr_ci"][1].as_f64()) {
                entry.1.push((step, lo, hi));
            }
        }
    }
    let sr_bands: Vec<vlngpt_common::plot::Band> =
        sr.values().enumerate().map(|(i, (_, band))| (i, band.clone())).collect();
    let sr_series: Vec<(String, Vec<(f64, f64)>)> =
        sr.into_iter().map(|(split, (points, _))| (format!("{split} (95% CI)"), points)).collect();
    let charts = [
        LineChart {
            title: "online loss".into(),
            x_label: "step".into(),
            // the loss is the weighted objective (ODT's -(log-lik + λ H), the teacher term or both)
            y_label: "nats".into(),
            series: vec![
                ("loss (objective)".into(), series(&train, "loss")),
                ("nll (sampled actions)".into(), series(&train, "nll")),
            ],
            bands: Vec::new(),
        },
        LineChart {
            title: "policy entropy and temperature".into(),
            x_label: "step".into(),
            y_label: "nats / λ".into(),
            series: vec![
                ("entropy".into(), series(&train, "entropy")),
                ("target".into(), series(&train, "target_entropy")),
                ("λ".into(), series(&train, "temperature")),
            ],
            bands: Vec::new(),
        },
        LineChart {
            title: "policy lag of trained trajectories".into(),
            x_label: "step".into(),
            y_label: "versions".into(),
            series: vec![("mean lag".into(), series(&train, "policy_lag_mean"))],
            bands: Vec::new(),
        },
        LineChart {
            title: "greedy success rate (goal-blind)".into(),
            x_label: "step (0: pre-trained)".into(),
            y_label: "SR (%)".into(),
            series: sr_series,
            bands: sr_bands,
        },
    ];
    for ext in ["png", "svg"] {
        draw_charts(&run_dir.join(format!("online_curves.{ext}")), &charts)?;
    }
    Ok(())
}
