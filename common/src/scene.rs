//! Scenes and worlds: a scene is one scan's graph with its all-pairs shortest paths and
//! candidate table, built once; a world is the set of scenes of a data source, shared
//! behind `Arc` by every environment that runs in it.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use rayon::prelude::*;

use crate::candidates::{Candidate, CandidateTable};
use crate::connectivity::{list_scans, ConnectivityRecord};
use crate::error::{Error, Result};
use crate::graph::{NavGraph, NodeId};
use crate::shortest_paths::ShortestPaths;

/// One scan, ready to simulate.
#[derive(Debug)]
pub struct Scene {
    /// The navigation graph.
    pub graph: NavGraph,
    /// All-pairs shortest distances and next hops.
    pub paths: ShortestPaths,
    /// Navigable candidates of every viewpoint.
    pub candidates: CandidateTable,
}

impl Scene {
    /// Precomputes paths and candidates of a graph.
    pub fn new(graph: NavGraph) -> Self {
        let paths = ShortestPaths::build(&graph);
        let candidates = CandidateTable::build(&graph);
        Self { graph, paths, candidates }
    }

    /// The scan id.
    pub fn scan(&self) -> &str {
        self.graph.scan()
    }

    /// Candidates at a node.
    #[inline]
    pub fn candidates_at(&self, node: NodeId) -> &[Candidate] {
        self.candidates.of(node)
    }

    /// The shortest-path teacher's action at `at` towards `goal`: STOP on the goal, else the
    /// move to the candidate on a shortest path (`None` when no candidate leads there).
    pub fn teacher_action(&self, at: NodeId, goal: NodeId) -> Option<crate::sim::Action> {
        if at == goal {
            return Some(crate::sim::Action::Stop);
        }
        let hop = self.paths.next_hop(at, goal);
        self.candidates_at(at).iter().position(|c| c.viewpoint == hop).map(crate::sim::Action::Move)
    }

    /// Resolves viewpoint ids to nodes.
    pub fn nodes(&self, viewpoints: &[String]) -> Result<Vec<NodeId>> {
        viewpoints.iter().map(|v| self.graph.node(v)).collect()
    }
}

/// All scenes of a data source, keyed by scan id.
#[derive(Debug, Clone, Default)]
pub struct World {
    scenes: BTreeMap<String, Arc<Scene>>,
}

impl World {
    /// Loads every scan of `data_dir/connectivity` (the scans of `scans.txt`, or every
    /// connectivity file), in parallel.
    pub fn load(data_dir: &Path) -> Result<Self> {
        let scans = list_scans(data_dir)?;
        Self::load_scans(data_dir, &scans)
    }

    /// Loads the given scans.
    pub fn load_scans(data_dir: &Path, scans: &[String]) -> Result<Self> {
        let scenes: Result<Vec<_>> = scans
            .par_iter()
            .map(|scan| Ok((scan.clone(), Arc::new(Scene::new(NavGraph::load(data_dir, scan)?)))))
            .collect();
        Ok(Self { scenes: scenes?.into_iter().collect() })
    }

    /// Builds a world from in-memory connectivity records (the embedded environment).
    pub fn from_records(records: &BTreeMap<String, Vec<ConnectivityRecord>>) -> Result<Self> {
        let scenes: Result<Vec<_>> = records
            .par_iter()
            .map(|(scan, recs)| {
                let source = format!("<embedded>/connectivity/{scan}_connectivity.json");
                let graph = NavGraph::from_records(scan, recs, Path::new(&source))?;
                Ok((scan.clone(), Arc::new(Scene::new(graph))))
            })
            .collect();
        Ok(Self { scenes: scenes?.into_iter().collect() })
    }

    /// Builds a world from scenes already made.
    pub fn from_scenes(scenes: Vec<Scene>) -> Self {
        Self { scenes: scenes.into_iter().map(|s| (s.scan().to_string(), Arc::new(s))).collect() }
    }

    /// The scene of a scan.
    pub fn scene(&self, scan: &str) -> Result<&Arc<Scene>> {
        self.scenes.get(scan).ok_or_else(|| Error::UnknownScan(scan.to_string()))
    }

    /// Scan ids, sorted.
    pub fn scans(&self) -> impl Iterator<Item = &str> {
        self.scenes.keys().map(String::as_str)
    }

    /// All scenes.
    pub fn scenes(&self) -> impl Iterator<Item = &Arc<Scene>> {
        self.scenes.values()
    }

    /// Number of scans.
    pub fn len(&self) -> usize {
        self.scenes.len()
    }

    /// Whether the world has no scans.
    pub fn is_empty(&self) -> bool {
        self.scenes.is_empty()
    }
}
