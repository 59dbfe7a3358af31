//! The R2R metrics as the official evaluation defines them: TL, NE, SR, OSR, SPL, nDTW,
//! SDTW and CLS, per episode and aggregated. Success is NE < 3 m (strict). Distances are
//! shortest-path distances in the scan's graph.
//!
//! Where implementations differ we follow the official R2R script by default: SPL uses
//! the shortest start-to-goal distance and `sp / max(TL, sp)` (with the official special
//! case for a zero-length reference); [`SplLength::Reference`] gives HAMT's variant
//! (reference-path length, `max(TL, L, 0.01)`). nDTW/SDTW/CLS follow the reference
//! implementation of Ilharco et al. (2019) and Jain et al. (2019) as HAMT and DUET use
//! it, on the predicted viewpoint sequence exactly as given.

use serde::{Deserialize, Serialize};

use crate::graph::NodeId;
use crate::shortest_paths::ShortestPaths;

/// Success threshold, metres.
pub const SUCCESS_RADIUS: f64 = 3.0;

/// Which length SPL divides by.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SplLength {
    /// Shortest start-to-goal distance (official R2R evaluation).
    #[default]
    Shortest,
    /// Length of the reference path, with `max(TL, L, 0.01)` (HAMT).
    Reference,
}

/// Metrics of one episode. Rates are 0 or 1 here; [`Summary`] reports them x100.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// Instruction id.
    pub instr_id: String,
    /// Trajectory length (TL), metres.
    pub trajectory_length: f64,
    /// Navigation error (NE), metres.
    pub nav_error: f64,
    /// Distance to goal of the closest visited viewpoint, metres.
    pub oracle_error: f64,
    /// Success (NE < 3 m).
    pub success: f64,
    /// Oracle success.
    pub oracle_success: f64,
    /// Success weighted by path length.
    pub spl: f64,
    /// Normalised dynamic time warping.
    pub ndtw: f64,
    /// Success-weighted nDTW.
    pub sdtw: f64,
    /// Coverage weighted by length score.
    pub cls: f64,
    /// Number of moves (trajectory points minus one).
    pub steps: usize,
}

/// Dynamic-time-warping cost between a predicted and a reference node sequence.
pub fn dtw(paths: &ShortestPaths, prediction: &[NodeId], reference: &[NodeId]) -> f64 {
    let cols = reference.len() + 1;
    let mut prev = vec![f64::INFINITY; cols];
    let mut cur = vec![f64::INFINITY; cols];
    prev[0] = 0.0;
    for &p in prediction {
        cur[0] = f64::INFINITY;
        for (j, &r) in reference.iter().enumerate() {
            let best = prev[j + 1].min(cur[j]).min(prev[j]);
            cur[j + 1] = paths.distance(p, r) + best;
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[reference.len()]
}

/// nDTW = exp(-DTW / (3 * |reference|)).
pub fn ndtw(paths: &ShortestPaths, prediction: &[NodeId], reference: &[NodeId]) -> f64 {
    (-dtw(paths, prediction, reference) / (SUCCESS_RADIUS * reference.len() as f64)).exp()
}

/// CLS = PC * LS with PC the mean over reference nodes of exp(-min_v d(u, v) / 3),
/// EPL = PC * L(reference), LS = EPL / (EPL + |EPL - L(prediction)|). When both lengths
/// are zero LS is taken as 1 (a perfect length match; the reference code divides 0/0).
pub fn cls(paths: &ShortestPaths, prediction: &[NodeId], reference: &[NodeId]) -> f64 {
    let coverage = reference
        .iter()
        .map(|&u| {
            let nearest = prediction.iter().map(|&v| paths.distance(u, v)).fold(f64::INFINITY, f64::min);
            (-nearest / SUCCESS_RADIUS).exp()
        })
        .sum::<f64>()
        / reference.len() as f64;
    let expected = coverage * paths.path_length(reference);
    let denominator = expected + (expected - paths.path_length(prediction)).abs();
    let length_score = if denominator == 0.0 { 1.0 } else { expected / denominator };
    coverage * length_score
}

/// Scores one predicted node sequence (start first) against a reference path.
pub fn score_episode(
    paths: &ShortestPaths,
    instr_id: &str,
    prediction: &[NodeId],
    reference: &[NodeId],
    spl_length: SplLength,
) -> EpisodeMetrics {
    let goal = *reference.last().expect("reference paths are never empty");
    let start = reference[0];
    let last = *prediction.last().expect("predictions are never empty");
    let nav_error = paths.distance(last, goal);
    let oracle_error = prediction.iter().map(|&v| paths.distance(v, goal)).fold(f64::INFINITY, f64::min);
    let trajectory_length = paths.path_length(prediction);
    let success = nav_error < SUCCESS_RADIUS;
    let spl = if !success {
        0.0
    } else {
        match spl_length {
            SplLength::Shortest => {
                let shortest = paths.distance(start, goal);
                if shortest > 0.0 {
                    shortest / trajectory_length.max(shortest)
                } else if trajectory_length == 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
            SplLength::Reference => {
                let reference_length = paths.path_length(reference);
                reference_length / trajectory_length.max(reference_length).max(0.01)
            }
        }
    };
    let ndtw = ndtw(paths, prediction, reference);
    EpisodeMetrics {
        instr_id: instr_id.to_string(),
        trajectory_length,
        nav_error,
        oracle_error,
        success: f64::from(u8::from(success)),
        oracle_success: f64::from(u8::from(oracle_error < SUCCESS_RADIUS)),
        spl,
        ndtw,
        sdtw: if success { ndtw } else { 0.0 },
        cls: cls(paths, prediction, reference),
        steps: prediction.len().saturating_sub(1),
    }
}

/// Aggregated metrics: TL, NE and steps are means in metres/moves; the rest are means x100.
/// SR and OSR carry 95 % Wilson intervals, SPL and nDTW 95 % bootstrap intervals over the
/// episodes (x100, see [`crate::stats`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Number of episodes.
    pub episodes: usize,
    /// Mean trajectory length, metres.
    pub tl: f64,
    /// Mean navigation error, metres.
    pub ne: f64,
    /// Success rate, percent.
    pub sr: f64,
    /// Oracle success rate, percent.
    pub osr: f64,
    /// SPL, percent.
    pub spl: f64,
    /// nDTW, percent.
    pub ndtw: f64,
    /// SDTW, percent.
    pub sdtw: f64,
    /// CLS, percent.
    pub cls: f64,
    /// Mean number of moves.
    pub steps: f64,
    /// 95 % interval of SR.
    #[serde(default)]
    pub sr_ci: [f64; 2],
    /// 95 % interval of OSR.
    #[serde(default)]
    pub osr_ci: [f64; 2],
    /// 95 % interval of SPL.
    #[serde(default)]
    pub spl_ci: [f64; 2],
    /// 95 % interval of nDTW.
    #[serde(default)]
    pub ndtw_ci: [f64; 2],
}

impl Summary {
    /// Aggregates per-episode metrics.
    pub fn from_episodes<'a>(metrics: impl IntoIterator<Item = &'a EpisodeMetrics>) -> Self {
        let mut s = Summary::default();
        let mut spl = Vec::new();
        let mut ndtw = Vec::new();
        for m in metrics {
            spl.push(m.spl);
            ndtw.push(m.ndtw);
            s.episodes += 1;
            s.tl += m.trajectory_length;
            s.ne += m.nav_error;
            s.sr += m.success;
            s.osr += m.oracle_success;
            s.spl += m.spl;
            s.ndtw += m.ndtw;
            s.sdtw += m.sdtw;
            s.cls += m.cls;
            s.steps += m.steps as f64;
        }
        if s.episodes > 0 {
            let n = s.episodes as f64;
            s.tl /= n;
            s.ne /= n;
            s.steps /= n;
            let pct = |[lo, hi]: [f64; 2]| [100.0 * lo, 100.0 * hi];
            s.sr_ci = pct(crate::stats::wilson(s.sr, s.episodes, crate::stats::Z95));
            s.osr_ci = pct(crate::stats::wilson(s.osr, s.episodes, crate::stats::Z95));
            s.spl_ci = pct(crate::stats::bootstrap_mean_ci(&spl));
            s.ndtw_ci = pct(crate::stats::bootstrap_mean_ci(&ndtw));
            for rate in [&mut s.sr, &mut s.osr, &mut s.spl, &mut s.ndtw, &mut s.sdtw, &mut s.cls] {
                *rate *= 100.0 / n;
            }
        }
        s
    }
}

/// Renders summaries as an aligned text table, one row per labelled summary.
pub fn format_table(rows: &[(String, Summary)]) -> String {
    let header = ["", "episodes", "TL", "NE", "SR [95% CI]", "OSR [95% CI]", "SPL [95% CI]", "nDTW", "SDTW", "CLS"];
    let with_ci = |v: f64, [lo, hi]: [f64; 2]| format!("{v:.2} [{lo:.1}, {hi:.1}]");
    let mut cells: Vec<Vec<String>> = vec![header.iter().map(|s| s.to_string()).collect()];
    for (label, s) in rows {
        cells.push(vec![
            label.clone(),
            s.episodes.to_string(),
            format!("{:.2}", s.tl),
            format!("{:.2}", s.ne),
            with_ci(s.sr, s.sr_ci),
            with_ci(s.osr, s.osr_ci),
            with_ci(s.spl, s.spl_ci),
            format!("{:.2}", s.ndtw),
            format!("{:.2}", s.sdtw),
            format!("{:.2}", s.cls),
        ]);
    }
    let widths: Vec<usize> =
        (0..header.len()).map(|c| cells.iter().map(|row| row[c].len()).max().unwrap_or(0)).collect();
    let mut out = String::new();
    for (r, row) in cells.iter().enumerate() {
        let line: Vec<String> = row
            .iter()
            .enumerate()
            .map(
                |(c, cell)| {
                    if c == 0 {
                        format!("{cell:<w$}", w = widths[c])
                    } else {
                        format!("{cell:>w$}", w = widths[c])
                    }
                },
            )
            .collect();
        out.push_str(line.join("  ").trim_end());
        out.push('\n');
        if r == 0 {
            out.push_str(&"-".repeat(widths.iter().sum::<usize>() + 2 * (widths.len() - 1)));
            out.push('\n');
        }
    }
    out
}

/// A split's per-episode metrics as written beside its predictions
/// (`<split>_preds.metrics.json`): what `vlngpt compare` pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsFile {
    /// The split.
    pub split: String,
    /// Identity of the split's task data (the source's name and a hash of the split's
    /// paths); empty when unknown.
    #[serde(default)]
    pub data: String,
    /// The aggregate.
    pub summary: Summary,
    /// Every episode.
    pub episodes: Vec<EpisodeMetrics>,
}

impl MetricsFile {
    /// The metrics file of `episodes` of `split` (task data `data`), with their summary.
    pub fn new(split: &str, data: &str, episodes: &[EpisodeMetrics]) -> Self {
        Self {
            split: split.to_string(),
            data: data.to_string(),
            summary: Summary::from_episodes(episodes),
            episodes: episodes.to_vec(),
        }
    }

    /// Writes it as pretty JSON, creating parent directories: beside it first, then
    /// renamed over, so a crash never leaves a truncated file where an evaluation was.
    pub fn write(&self, path: &std::path::Path) -> crate::Result<()> {
        let bytes = serde_json::to_vec_pretty(self).map_err(|e| crate::Error::json(path, e))?;
        let tmp = path.with_extension("json.partial");
        crate::error::write_file(&tmp, &bytes)?;
        std::fs::rename(&tmp, path).map_err(|e| crate::Error::io(path, e))
    }
}

/// A per-episode figure and its name.
pub type NamedMetric = (&'static str, fn(&EpisodeMetrics) -> f64);

/// The per-episode figures `vlngpt compare` pairs, with their names (rates x100).
pub const COMPARED: [NamedMetric; 6] = [
    ("SR", |m| 100.0 * m.success),
    ("OSR", |m| 100.0 * m.oracle_success),
    ("SPL", |m| 100.0 * m.spl),
    ("nDTW", |m| 100.0 * m.ndtw),
    ("NE", |m| m.nav_error),
    ("TL", |m| m.trajectory_length),
];

/// Paired differences B − A per metric over the same episodes; refuses files of different
/// splits, data or episode sets with a message naming the difference.
pub fn paired_comparison(
    a: &MetricsFile,
    b: &MetricsFile,
) -> std::result::Result<Vec<(&'static str, crate::stats::PairedDifference)>, String> {
    pooled_comparison(&[(a, b)])
}

/// Paired differences B − A per metric pooled over several pairs of evaluations of the
/// same episodes (one pair per seed, say): per episode, each side's figure is averaged
/// over the pairs, then one paired bootstrap resamples episodes, so the interval is that
/// of the mean difference over the pairs. Every file must evaluate the episodes of the
/// first; a pair that does not is refused, naming it (1-based) and the difference.
pub fn pooled_comparison(
    pairs: &[(&MetricsFile, &MetricsFile)],
) -> std::result::Result<Vec<(&'static str, crate::stats::PairedDifference)>, String> {
    let Some(&(first, _)) = pairs.first() else { return Err("no evaluations to compare".into()) };
    let named = |k: usize, why: String| if pairs.len() > 1 { format!("pair {}: {why}", k + 1) } else { why };
    // every file's episodes in the order of the first pair's A
    let (mut a_sides, mut b_sides): (Vec<Vec<&EpisodeMetrics>>, Vec<Vec<&EpisodeMetrics>>) = (Vec::new(), Vec::new());
    for (k, &(a, b)) in pairs.iter().enumerate() {
        // (the first pair's A is `first`: its own errors need no "against the first pair")
        let in_order = |file, side: &str| -> std::result::Result<Vec<&EpisodeMetrics>, String> {
            let aligned = aligned_episodes(first, file).map_err(|why| {
                named(k, if k == 0 { why } else { format!("its {side} against the first pair's A: {why}") })
            })?;
            Ok(aligned.into_iter().map(|(_, y)| y).collect())
        };
        a_sides.push(in_order(a, "A")?);
        b_sides.push(in_order(b, "B")?);
    }
    let n = pairs.len() as f64;
    // each episode's figure on one side, averaged over the pairs
    let mean = |f: fn(&EpisodeMetrics) -> f64, sides: &[Vec<&EpisodeMetrics>]| -> Vec<f64> {
        (0..first.episodes.len()).map(|i| sides.iter().map(|s| f(s[i])).sum::<f64>() / n).collect()
    };
    Ok(COMPARED
        .iter()
        .map(|(name, f)| (*name, crate::stats::paired_bootstrap(&mean(*f, &a_sides), &mean(*f, &b_sides))))
        .collect())
}

/// The episodes of `a` paired with the same episodes of `b`, in `a`'s order; refuses files
/// of different splits, data or episode sets with a message naming the difference.
fn aligned_episodes<'a>(
    a: &'a MetricsFile,
    b: &'a MetricsFile,
) -> std::result::Result<Vec<(&'a EpisodeMetrics, &'a EpisodeMetrics)>, String> {
    if a.split != b.split {
        return Err(format!("different splits: '{}' vs '{}'", a.split, b.split));
    }
    if !a.data.is_empty() && !b.data.is_empty() && a.data != b.data {
        return Err(format!("different data: '{}' vs '{}'", a.data, b.data));
    }
    let ids = |f: &MetricsFile| -> std::collections::BTreeSet<String> {
        f.episodes.iter().map(|m| m.instr_id.clone()).collect()
    };
    let (ia, ib) = (ids(a), ids(b));
    if ia != ib {
        let only_a: Vec<&String> = ia.difference(&ib).take(3).collect();
        let only_b: Vec<&String> = ib.difference(&ia).take(3).collect();
        return Err(format!(
            "different episode sets: {} vs {} episodes; only in A: {} ({}), only in B: {} ({})",
            ia.len(),
            ib.len(),
            ia.difference(&ib).count(),
            only_a.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
            ib.difference(&ia).count(),
            only_b.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
        ));
    }
    if ia.len() != a.episodes.len() || ib.len() != b.episodes.len() {
        return Err("an episode appears twice in one of the files".into());
    }
    let by_id: std::collections::HashMap<&str, &EpisodeMetrics> =
        b.episodes.iter().map(|m| (m.instr_id.as_str(), m)).collect();
    Ok(a.episodes.iter().map(|m| (m, by_id[m.instr_id.as_str()])).collect())
}
