//! Prediction files in the official R2R format — a JSON list of
//! `{"instr_id": "<path_id>_<k>", "trajectory": [[viewpoint, heading, elevation], ...]}` —
//! and scoring them against a split like the official evaluation script: every episode
//! of the split must be predicted, the trajectory must start at the episode's start,
//! the first prediction of an instr_id counts, and ids outside the split are ignored.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::error::{read_file, write_file, Error, Result};
use crate::metrics::{score_episode, EpisodeMetrics, SplLength};
use crate::r2r::NavEpisode;

/// One trajectory point: viewpoint id, heading and elevation (radians).
pub type TrajectoryPoint = (String, f64, f64);

/// One prediction of the official format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// `<path_id>_<k>`.
    pub instr_id: String,
    /// Visited viewpoints with the agent's heading and elevation, start first.
    pub trajectory: Vec<TrajectoryPoint>,
}

/// Reads a prediction file.
pub fn read_predictions(path: &Path) -> Result<Vec<Prediction>> {
    let bytes = read_file(path)?;
    let predictions: Vec<Prediction> = serde_json::from_slice(&bytes).map_err(|e| Error::json(path, e))?;
    for (i, p) in predictions.iter().enumerate() {
        if p.trajectory.is_empty() {
            return Err(Error::invalid(path, format!("entry {i} ({}): field 'trajectory' is empty", p.instr_id)));
        }
    }
    Ok(predictions)
}

/// Writes a prediction file.
pub fn write_predictions(path: &Path, predictions: &[Prediction]) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(predictions).map_err(|e| Error::json(path, e))?;
    write_file(path, &bytes)
}

/// What scoring a prediction file found besides the metrics.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScoreReport {
    /// Predictions whose instr_id is not in the split (ignored, as officially).
    pub ignored_unknown: usize,
    /// Repeated predictions of an instr_id after its first one (ignored).
    pub ignored_duplicates: usize,
}

/// Scores predictions against the episodes of a split; `source` names the file in errors.
pub fn score_predictions(
    episodes: &[Arc<NavEpisode>],
    predictions: &[Prediction],
    spl_length: SplLength,
    source: &Path,
) -> Result<(Vec<EpisodeMetrics>, ScoreReport)> {
    let mut by_id: HashMap<&str, &Prediction> = HashMap::with_capacity(predictions.len());
    let known: HashMap<&str, usize> =
        episodes.iter().enumerate().map(|(i, e)| (e.episode.instr_id.as_str(), i)).collect();
    let mut report = ScoreReport::default();
    for p in predictions {
        if !known.contains_key(p.instr_id.as_str()) {
            report.ignored_unknown += 1;
        } else if by_id.contains_key(p.instr_id.as_str()) {
            report.ignored_duplicates += 1;
        } else {
            by_id.insert(p.instr_id.as_str(), p);
        }
    }
    let missing: Vec<&str> =
        episodes.iter().map(|e| e.episode.instr_id.as_str()).filter(|id| !by_id.contains_key(id)).collect();
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(5).copied().collect();
        return Err(Error::invalid(
            source,
            format!(
                "missing {} of {} instruction ids of the split (first: {})",
                missing.len(),
                episodes.len(),
                shown.join(", ")
            ),
        ));
    }
    let mut out = Vec::with_capacity(episodes.len());
    for nav in episodes {
        let episode = &nav.episode;
        if !episode.has_goal() {
            return Err(Error::invalid(
                source,
                format!("{}: the split has no ground-truth path (test split?), it cannot be scored", episode.instr_id),
            ));
        }
        let prediction = by_id[episode.instr_id.as_str()];
        let graph = &nav.scene.graph;
        let nodes = prediction
            .trajectory
            .iter()
            .map(|(viewpoint, _, _)| {
                graph.try_node(viewpoint).ok_or_else(|| {
                    Error::invalid(
                        source,
                        format!(
                            "{}: trajectory viewpoint '{viewpoint}' is not in scan {}",
                            episode.instr_id, episode.scan
                        ),
                    )
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if nodes[0] != nav.start() {
            return Err(Error::invalid(
                source,
                format!(
                    "{}: trajectory starts at '{}' but the episode starts at '{}'",
                    episode.instr_id, prediction.trajectory[0].0, episode.path[0]
                ),
            ));
        }
        out.push(score_episode(&nav.scene.paths, &episode.instr_id, &nodes, &nav.path, spl_length));
    }
    Ok((out, report))
}
