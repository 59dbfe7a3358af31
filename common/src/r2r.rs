//! R2R task files (`tasks/R2R_<split>.json`) and their expansion into one episode per
//! instruction, with instr_id `<path_id>_<k>`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::error::{read_file, write_file, Error, Result};
use crate::geometry::{heading_step, VIEW_STEP};
use crate::graph::NodeId;
use crate::scene::{Scene, World};

/// The splits of R2R, in the order they are listed.
pub const R2R_SPLITS: [&str; 4] = ["train", "val_seen", "val_unseen", "test"];

/// One path of an R2R task file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct R2rPath {
    /// Reference path length in metres (absent in some derived files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance: Option<f64>,
    /// Scan id.
    pub scan: String,
    /// Path id.
    pub path_id: u64,
    /// Viewpoint ids, start first (only the start in the test split).
    pub path: Vec<String>,
    /// Start heading, radians.
    pub heading: f64,
    /// Instructions (three per path in R2R).
    pub instructions: Vec<String>,
}

/// One instruction-following episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `<path_id>_<k>`.
    pub instr_id: String,
    /// Path id.
    pub path_id: u64,
    /// Scan id.
    pub scan: String,
    /// Reference path (viewpoint ids), start first.
    pub path: Vec<String>,
    /// Start heading, radians.
    pub heading: f64,
    /// Reference length from the task file, metres.
    pub distance: Option<f64>,
    /// The instruction text.
    pub instruction: String,
}

impl Episode {
    /// Whether the episode has a goal (false for test-split episodes).
    pub fn has_goal(&self) -> bool {
        self.path.len() > 1
    }
}

/// Path of the task file of `split` under a data directory.
pub fn task_path(data_dir: &Path, split: &str) -> PathBuf {
    data_dir.join("tasks").join(format!("R2R_{split}.json"))
}

/// Reads and checks one task file.
pub fn read_task_file(path: &Path) -> Result<Vec<R2rPath>> {
    let bytes = read_file(path)?;
    let paths: Vec<R2rPath> = serde_json::from_slice(&bytes).map_err(|e| Error::json(path, e))?;
    for (i, p) in paths.iter().enumerate() {
        if p.path.is_empty() {
            return Err(Error::invalid(path, format!("entry {i} (path_id {}): field 'path' is empty", p.path_id)));
        }
        if p.instructions.is_empty() {
            return Err(Error::invalid(
                path,
                format!("entry {i} (path_id {}): field 'instructions' is empty", p.path_id),
            ));
        }
        if !p.heading.is_finite() {
            return Err(Error::invalid(
                path,
                format!("entry {i} (path_id {}): field 'heading' is not finite", p.path_id),
            ));
        }
    }
    Ok(paths)
}

/// Writes a task file in R2R's layout.
pub fn write_task_file(path: &Path, paths: &[R2rPath]) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(paths).map_err(|e| Error::json(path, e))?;
    write_file(path, &bytes)
}

/// One episode per instruction, instr_id `<path_id>_<k>`.
pub fn expand(paths: &[R2rPath]) -> Vec<Episode> {
    paths
        .iter()
        .flat_map(|p| {
            p.instructions.iter().enumerate().map(move |(k, instruction)| Episode {
                instr_id: format!("{}_{k}", p.path_id),
                path_id: p.path_id,
                scan: p.scan.clone(),
                path: p.path.clone(),
                heading: p.heading,
                distance: p.distance,
                instruction: instruction.clone(),
            })
        })
        .collect()
}

/// An episode resolved against its scene: nodes instead of viewpoint ids. The fields the
/// simulator reads on every reset come first and together (`repr(C)`), so dealing a new
/// episode touches one cache line.
#[derive(Debug, Clone)]
#[repr(C)]
pub struct NavEpisode {
    start: NodeId,
    goal: NodeId,
    start_heading: f64,
    /// Its scene.
    pub scene: Arc<Scene>,
    /// Reference path as nodes.
    pub path: Vec<NodeId>,
    /// The episode data.
    pub episode: Episode,
}

impl NavEpisode {
    /// Resolves nothing itself: `path` must be nodes of `scene` (see [`resolve`]), non-empty.
    pub fn new(episode: Episode, scene: Arc<Scene>, path: Vec<NodeId>) -> Self {
        let start = path.first().copied().unwrap_or_default();
        let goal = if path.len() > 1 { path[path.len() - 1] } else { NodeId::MAX };
        let start_heading = heading_step(episode.heading) as f64 * VIEW_STEP;
        Self { start, goal, start_heading, scene, path, episode }
    }

    /// The start node.
    #[inline]
    pub fn start(&self) -> NodeId {
        self.start
    }

    /// The goal node, when the episode has one.
    #[inline]
    pub fn goal(&self) -> Option<NodeId> {
        (self.goal != NodeId::MAX).then_some(self.goal)
    }

    /// The start heading snapped to the nearest of the 12 discrete headings, as the
    /// simulator starts the agent.
    #[inline]
    pub fn start_heading(&self) -> f64 {
        self.start_heading
    }
}

/// Resolves episodes against a world; `source` names the task file in errors.
pub fn resolve(world: &World, episodes: Vec<Episode>, source: &Path) -> Result<Vec<Arc<NavEpisode>>> {
    episodes
        .into_iter()
        .map(|episode| {
            let scene = world
                .scene(&episode.scan)
                .map_err(|_| {
                    Error::invalid(
                        source,
                        format!("{}: scan '{}' has no connectivity graph", episode.instr_id, episode.scan),
                    )
                })?
                .clone();
            let path = episode
                .path
                .iter()
                .map(|v| {
                    scene.graph.try_node(v).ok_or_else(|| {
                        Error::invalid(
                            source,
                            format!(
                                "{}: viewpoint '{v}' is not an included viewpoint of scan {}",
                                episode.instr_id, episode.scan
                            ),
                        )
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            if path.is_empty() {
                return Err(Error::invalid(source, format!("{}: empty path", episode.instr_id)));
            }
            Ok(Arc::new(NavEpisode::new(episode, scene, path)))
        })
        .collect()
}
