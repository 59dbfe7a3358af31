//! Data sources: an R2R-layout data directory (real R2R, or an embedded environment
//! written to disk) or the embedded environment generated in memory, the default when no
//! directory is given. Either way the result is a [`NavData`]: a world of scenes, task
//! paths per split and, when available, view features.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::embedded::{EmbeddedConfig, EmbeddedEnv, FEATURE_FILE};
use crate::error::{Error, Result};
use crate::features::FeatureStore;
use crate::r2r::{expand, read_task_file, resolve, task_path, NavEpisode, R2rPath, R2R_SPLITS};
use crate::scene::World;

/// Where navigation data comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum DataSource {
    /// The embedded environment, generated in memory.
    Embedded(EmbeddedConfig),
    /// A data directory in R2R's layout.
    Dir(PathBuf),
}

impl DataSource {
    /// A directory if given, else the embedded environment with `seed`.
    pub fn from_args(data_dir: Option<&Path>, seed: u64) -> Self {
        match data_dir {
            Some(dir) => DataSource::Dir(dir.to_path_buf()),
            None => DataSource::Embedded(EmbeddedConfig { seed, ..EmbeddedConfig::default() }),
        }
    }
}

/// Loaded navigation data.
#[derive(Debug, Clone)]
pub struct NavData {
    /// Human-readable name of the source.
    pub name: String,
    /// All scenes.
    pub world: World,
    /// Task paths per split.
    pub splits: BTreeMap<String, Vec<R2rPath>>,
    /// View features when the source has them.
    pub features: Option<FeatureStore>,
    /// The task file of each split (a label for in-memory data), for error messages.
    pub sources: BTreeMap<String, PathBuf>,
}

impl NavData {
    /// Loads a data source.
    pub fn load(source: &DataSource) -> Result<Self> {
        match source {
            DataSource::Embedded(config) => Self::from_embedded(&EmbeddedEnv::generate(config)?),
            DataSource::Dir(dir) => Self::load_dir(dir),
        }
    }

    /// Wraps a generated embedded environment.
    pub fn from_embedded(env: &EmbeddedEnv) -> Result<Self> {
        let sources = env
            .splits
            .keys()
            .map(|s| (s.clone(), PathBuf::from(format!("<embedded seed {}>/tasks/R2R_{s}.json", env.config.seed))))
            .collect();
        Ok(Self {
            name: format!("embedded (seed {})", env.config.seed),
            world: env.world()?,
            splits: env.splits.clone(),
            features: Some(env.features.clone()),
            sources,
        })
    }

    /// Loads a data directory: every connectivity graph, every `tasks/R2R_<split>.json`
    /// present (the four R2R splits, and any other `R2R_*.json`), and the project's own
    /// feature file if present.
    pub fn load_dir(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::io(dir, std::io::Error::new(std::io::ErrorKind::NotFound, "data directory not found")));
        }
        let world = World::load(dir)?;
        let mut splits = BTreeMap::new();
        let mut sources = BTreeMap::new();
        for split in split_names(dir)? {
            let path = task_path(dir, &split);
            splits.insert(split.clone(), read_task_file(&path)?);
            sources.insert(split, path);
        }
        let feature_path = dir.join(FEATURE_FILE);
        let features = if feature_path.exists() { Some(FeatureStore::load_safetensors(&feature_path)?) } else { None };
        Ok(Self { name: dir.display().to_string(), world, splits, features, sources })
    }

    /// Split names, R2R's first.
    pub fn split_names(&self) -> Vec<String> {
        order_splits(self.splits.keys().cloned().collect())
    }

    /// Task paths of a split.
    pub fn paths(&self, split: &str) -> Result<&[R2rPath]> {
        self.splits
            .get(split)
            .map(Vec::as_slice)
            .ok_or_else(|| Error::UnknownSplit { split: split.to_string(), available: self.split_names().join(", ") })
    }

    /// Episodes of a split (one per instruction), resolved against the world.
    pub fn episodes(&self, split: &str) -> Result<Vec<Arc<NavEpisode>>> {
        let paths = self.paths(split)?;
        let source = self.sources.get(split).cloned().unwrap_or_default();
        resolve(&self.world, expand(paths), &source)
    }

    /// The instructions' episodes of the splits `keep` accepts, in split order (what an
    /// instruction encoder embeds before a run).
    pub fn instruction_episodes(&self, keep: impl Fn(&str) -> bool) -> Result<Vec<crate::r2r::Episode>> {
        let mut out = Vec::new();
        for split in self.split_names().iter().filter(|s| keep(s)) {
            out.extend(self.episodes(split)?.into_iter().map(|e| e.episode.clone()));
        }
        Ok(out)
    }
}

/// Split names present under `dir/tasks` (files `R2R_<split>.json`).
pub fn split_names(dir: &Path) -> Result<Vec<String>> {
    let tasks = dir.join("tasks");
    let entries = std::fs::read_dir(&tasks).map_err(|e| Error::io(&tasks, e))?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(&tasks, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(split) = name.strip_prefix("R2R_").and_then(|s| s.strip_suffix(".json")) {
            names.push(split.to_string());
        }
    }
    Ok(order_splits(names))
}

fn order_splits(mut names: Vec<String>) -> Vec<String> {
    names.sort_by_key(|n| (R2R_SPLITS.iter().position(|s| s == n).unwrap_or(R2R_SPLITS.len()), n.clone()));
    names
}
