//! The navigation graph of one scan: included viewpoints, their positions, and the
//! navigable edges weighted by Euclidean distance. Built from connectivity records with
//! full validation, so a bad file is reported by name and never panics later.

use std::collections::HashMap;
use std::path::Path;

use crate::connectivity::{connectivity_path, read_records, ConnectivityRecord};
use crate::error::{Error, Result};
use crate::geometry::euclidean;

/// Index of a viewpoint inside its scan's graph.
pub type NodeId = u32;

/// The navigation graph of one scan (compressed adjacency lists).
#[derive(Debug, Clone)]
pub struct NavGraph {
    scan: String,
    ids: Vec<String>,
    positions: Vec<[f64; 3]>,
    index: HashMap<String, NodeId>,
    offsets: Vec<u32>,
    neighbours: Vec<NodeId>,
    weights: Vec<f64>,
}

impl NavGraph {
    /// Loads `connectivity/<scan>_connectivity.json` under `data_dir`.
    pub fn load(data_dir: &Path, scan: &str) -> Result<Self> {
        let path = connectivity_path(data_dir, scan);
        let records = read_records(&path)?;
        Self::from_records(scan, &records, &path)
    }

    /// Builds and validates a graph; `source` names the file in errors.
    ///
    /// An edge joins two records that are both `included` and mark each other
    /// `unobstructed`; an edge marked on one side only is an error.
    pub fn from_records(scan: &str, records: &[ConnectivityRecord], source: &Path) -> Result<Self> {
        let n = records.len();
        let bad = |message: String| Error::invalid(source, message);
        let mut record_to_node = vec![u32::MAX; n];
        let mut ids = Vec::new();
        let mut positions = Vec::new();
        let mut index = HashMap::new();
        for (i, record) in records.iter().enumerate() {
            if record.pose.len() != 16 {
                return Err(bad(format!(
                    "record {i} ({}): field 'pose' has {} values, expected 16",
                    record.image_id,
                    record.pose.len()
                )));
            }
            if record.unobstructed.len() != n {
                return Err(bad(format!(
                    "record {i} ({}): field 'unobstructed' has {} entries for {n} records, so its edge indices are out of range",
                    record.image_id,
                    record.unobstructed.len()
                )));
            }
            if !record.visible.is_empty() && record.visible.len() != n {
                return Err(bad(format!(
                    "record {i} ({}): field 'visible' has {} entries for {n} records",
                    record.image_id,
                    record.visible.len()
                )));
            }
            if record.unobstructed[i] {
                return Err(bad(format!("record {i} ({}): unobstructed edge to itself", record.image_id)));
            }
            let position = [record.pose[3], record.pose[7], record.pose[11]];
            if position.iter().any(|v| !v.is_finite()) {
                return Err(bad(format!("record {i} ({}): non-finite position in 'pose'", record.image_id)));
            }
            if !record.included {
                continue;
            }
            let node = ids.len() as NodeId;
            if index.insert(record.image_id.clone(), node).is_some() {
                return Err(bad(format!("record {i}: duplicate image_id '{}'", record.image_id)));
            }
            record_to_node[i] = node;
            ids.push(record.image_id.clone());
            positions.push(position);
        }
        for (i, record) in records.iter().enumerate() {
            for (j, &open) in record.unobstructed.iter().enumerate() {
                if open && !records[j].unobstructed[i] {
                    return Err(bad(format!(
                        "asymmetric edge: record {i} ({}) is unobstructed to record {j} ({}) but not the reverse",
                        record.image_id, records[j].image_id
                    )));
                }
            }
        }
        let mut offsets = Vec::with_capacity(ids.len() + 1);
        let mut neighbours = Vec::new();
        let mut weights = Vec::new();
        offsets.push(0);
        for (i, record) in records.iter().enumerate() {
            if !record.included {
                continue;
            }
            for (j, &open) in record.unobstructed.iter().enumerate() {
                if open && records[j].included {
                    let target = record_to_node[j];
                    neighbours.push(target);
                    weights.push(euclidean(positions[record_to_node[i] as usize], positions[target as usize]));
                }
            }
            offsets.push(neighbours.len() as u32);
        }
        Ok(Self { scan: scan.to_string(), ids, positions, index, offsets, neighbours, weights })
    }

    /// The scan id.
    pub fn scan(&self) -> &str {
        &self.scan
    }

    /// Number of (included) viewpoints.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// Whether the graph has no viewpoints.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Number of undirected edges.
    pub fn edge_count(&self) -> usize {
        self.neighbours.len() / 2
    }

    /// The node of a viewpoint id.
    pub fn node(&self, viewpoint: &str) -> Result<NodeId> {
        self.index
            .get(viewpoint)
            .copied()
            .ok_or_else(|| Error::UnknownViewpoint { scan: self.scan.clone(), viewpoint: viewpoint.to_string() })
    }

    /// The node of a viewpoint id, if it exists.
    pub fn try_node(&self, viewpoint: &str) -> Option<NodeId> {
        self.index.get(viewpoint).copied()
    }

    /// The viewpoint id of a node.
    pub fn id(&self, node: NodeId) -> &str {
        &self.ids[node as usize]
    }

    /// Position of a node (metres).
    pub fn position(&self, node: NodeId) -> [f64; 3] {
        self.positions[node as usize]
    }

    /// Neighbours of a node with edge lengths.
    pub fn edges(&self, node: NodeId) -> impl Iterator<Item = (NodeId, f64)> + '_ {
        let range = self.offsets[node as usize] as usize..self.offsets[node as usize + 1] as usize;
        self.neighbours[range.clone()].iter().copied().zip(self.weights[range].iter().copied())
    }

    /// Neighbour nodes of a node.
    pub fn neighbours(&self, node: NodeId) -> &[NodeId] {
        &self.neighbours[self.offsets[node as usize] as usize..self.offsets[node as usize + 1] as usize]
    }

    /// All viewpoint ids in node order.
    pub fn ids(&self) -> &[String] {
        &self.ids
    }
}
