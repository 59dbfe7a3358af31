//! `vlngpt data check`: validates a data directory and reports what it holds (scans,
//! viewpoints, edges, episodes per split, features) and everything missing or
//! inconsistent. Problems make the check fail; notes are facts worth knowing (such as a
//! reference path that is not the shortest one) that do not.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::connectivity::list_scans;
use crate::dataset::split_names;
use crate::embedded::FEATURE_FILE;
use crate::features::FeatureStore;
use crate::graph::NavGraph;
use crate::r2r::{expand, read_task_file, task_path};
use crate::scene::{Scene, World};

/// Tolerance between a path's length and its `distance` field, metres (R2R rounds to cm).
pub const DISTANCE_TOLERANCE: f64 = 0.006;

/// What a split holds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SplitReport {
    /// Split name.
    pub name: String,
    /// Paths in the task file.
    pub paths: usize,
    /// Episodes (instructions).
    pub episodes: usize,
    /// Distinct scans.
    pub scans: usize,
    /// Paths with a ground-truth goal.
    pub paths_with_goal: usize,
    /// Paths whose length differs from `distance` by more than the tolerance.
    pub distance_mismatches: usize,
    /// Paths that are not a shortest path between their ends.
    pub not_shortest: usize,
}

/// The result of checking a data directory.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct DataReport {
    /// The directory.
    pub root: PathBuf,
    /// Scans loaded.
    pub scans: usize,
    /// Included viewpoints.
    pub viewpoints: usize,
    /// Navigable (undirected) edges.
    pub edges: usize,
    /// Per split.
    pub splits: Vec<SplitReport>,
    /// Feature file found, its width and viewpoint count.
    pub features: Option<(PathBuf, usize, usize)>,
    /// Problems (the check fails).
    pub problems: Vec<String>,
    /// Notes (the check passes).
    pub notes: Vec<String>,
}

impl DataReport {
    /// Whether no problem was found.
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Checks a data directory; a problem is reported, never raised.
pub fn check_data_dir(root: &Path) -> DataReport {
    check_data_dir_with(root, None)
}

/// The directory's own feature file, if any (its absence is a note: R2R's features come
/// separately).
fn default_features(path: &Path, report: &mut DataReport) -> Option<FeatureStore> {
    if !path.exists() {
        report.notes.push(format!("no feature file at {} (features are supplied separately for R2R)", path.display()));
        return None;
    }
    match FeatureStore::load_safetensors(path) {
        Ok(f) => {
            report.features = Some((path.to_path_buf(), f.dim(), f.len()));
            Some(f)
        }
        Err(e) => {
            report.problems.push(e.to_string());
            None
        }
    }
}

/// [`check_data_dir`] with a feature file of the caller's (e.g. HAMT's HDF5 given with
/// `--features`) instead of the directory's own: beside the path-level counts it reports
/// every viewpoint of every connectivity graph without features (an agent may step onto
/// any of them), so a file that does not cover the data fails here, before training.
pub fn check_data_dir_with(
    root: &Path,
    supplied: Option<(PathBuf, std::result::Result<FeatureStore, String>)>,
) -> DataReport {
    let mut report = DataReport { root: root.to_path_buf(), ..DataReport::default() };
    let scans = match list_scans(root) {
        Ok(scans) => scans,
        Err(e) => {
            report.problems.push(format!("connectivity: {e}"));
            return report;
        }
    };
    let mut world_scenes = Vec::new();
    for scan in &scans {
        match NavGraph::load(root, scan) {
            Ok(graph) => {
                report.viewpoints += graph.len();
                report.edges += graph.edge_count();
                world_scenes.push(Scene::new(graph));
            }
            Err(e) => report.problems.push(e.to_string()),
        }
    }
    report.scans = world_scenes.len();
    let world = World::from_scenes(world_scenes);
    let splits = match split_names(root) {
        Ok(splits) => splits,
        Err(e) => {
            report.problems.push(format!("tasks: {e}"));
            Vec::new()
        }
    };
    let (features_path, features) = match supplied {
        Some((path, loaded)) => match loaded {
            Ok(f) => {
                report.features = Some((path.clone(), f.dim(), f.len()));
                report.notes.push(format!(
                    "features {}: width {} in the file, {} used, {:.1} MB in memory ({}){}",
                    path.display(),
                    f.metadata().get("file_dim").cloned().unwrap_or_else(|| f.dim().to_string()),
                    f.dim(),
                    f.resident_bytes() as f64 / 1e6,
                    if f.is_lazy() { "values read from the file on demand" } else { "values held in memory" },
                    f.metadata()
                        .get("skipped_members")
                        .map(|n| format!(", {n} member(s) that are not <scan>_<viewpoint> datasets skipped"))
                        .unwrap_or_default()
                ));
                (path, Some(f))
            }
            Err(e) => {
                report.problems.push(e);
                (path, None)
            }
        },
        None => {
            let path = root.join(FEATURE_FILE);
            let f = default_features(&path, &mut report);
            (path, f)
        }
    };
    if let Some(f) = &features {
        let mut missing = Vec::new();
        let mut total = 0usize;
        for scan in &scans {
            if let Ok(scene) = world.scene(scan) {
                for id in scene.graph.ids() {
                    total += 1;
                    if !f.contains(scan, id) {
                        missing.push(format!("{scan}_{id}"));
                    }
                }
            }
        }
        if !missing.is_empty() {
            report.problems.push(format!(
                "{} of {total} viewpoints have no features in {} (e.g. {})",
                missing.len(),
                features_path.display(),
                missing.iter().take(5).cloned().collect::<Vec<_>>().join(", ")
            ));
        }
    }
    for split in splits {
        let path = task_path(root, &split);
        let paths = match read_task_file(&path) {
            Ok(p) => p,
            Err(e) => {
                report.problems.push(e.to_string());
                continue;
            }
        };
        let mut sr = SplitReport {
            name: split.clone(),
            paths: paths.len(),
            episodes: expand(&paths).len(),
            ..SplitReport::default()
        };
        let mut scans_seen = std::collections::BTreeSet::new();
        let mut mismatched = Vec::new();
        let mut missing_features = 0usize;
        for p in &paths {
            scans_seen.insert(p.scan.clone());
            let Ok(scene) = world.scene(&p.scan) else {
                report.problems.push(format!(
                    "{}: path_id {}: scan '{}' has no connectivity graph",
                    path.display(),
                    p.path_id,
                    p.scan
                ));
                continue;
            };
            let nodes: Vec<_> = p.path.iter().map(|v| (v, scene.graph.try_node(v))).collect();
            if let Some((v, _)) = nodes.iter().find(|(_, n)| n.is_none()) {
                report.problems.push(format!(
                    "{}: path_id {}: viewpoint '{v}' is not an included viewpoint of scan {}",
                    path.display(),
                    p.path_id,
                    p.scan
                ));
                continue;
            }
            let nodes: Vec<_> = nodes.into_iter().filter_map(|(_, n)| n).collect();
            if let Some(features) = &features {
                missing_features += p.path.iter().filter(|v| !features.contains(&p.scan, v)).count();
            }
            if nodes.len() < 2 {
                continue;
            }
            sr.paths_with_goal += 1;
            let length = scene.paths.path_length(&nodes);
            if !length.is_finite() {
                report.problems.push(format!(
                    "{}: path_id {}: consecutive viewpoints are not connected",
                    path.display(),
                    p.path_id
                ));
                continue;
            }
            let edge_length: f64 = nodes
                .windows(2)
                .map(|w| crate::geometry::euclidean(scene.graph.position(w[0]), scene.graph.position(w[1])))
                .sum();
            if let Some(distance) = p.distance {
                if (edge_length - distance).abs() > DISTANCE_TOLERANCE {
                    sr.distance_mismatches += 1;
                    mismatched.push(p.path_id);
                }
            }
            let shortest = scene.paths.distance(nodes[0], nodes[nodes.len() - 1]);
            if length > shortest + 1e-6 {
                sr.not_shortest += 1;
            }
        }
        sr.scans = scans_seen.len();
        if !mismatched.is_empty() {
            mismatched.truncate(10);
            report.notes.push(format!(
                "{split}: {} path(s) whose length differs from 'distance' by more than {DISTANCE_TOLERANCE} m (path_id {:?})",
                sr.distance_mismatches, mismatched
            ));
        }
        if sr.not_shortest > 0 {
            report.notes.push(format!("{split}: {} reference path(s) are not a shortest path", sr.not_shortest));
        }
        if missing_features > 0 {
            report.problems.push(format!(
                "{split}: {missing_features} path viewpoint(s) have no features in {}",
                features_path.display()
            ));
        }
        report.splits.push(sr);
    }
    if report.splits.is_empty() {
        report.problems.push(format!("no task files under {}", root.join("tasks").display()));
    }
    report
}
