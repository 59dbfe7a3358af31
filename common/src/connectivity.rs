//! Reading and writing Matterport3D connectivity files
//! (`connectivity/<scan>_connectivity.json`): one record per panoramic viewpoint with its
//! pose and its navigable (`unobstructed`) neighbours. Validation lives in [`crate::graph`].

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{read_file, write_file, Error, Result};

/// One viewpoint record of a connectivity file, as the Matterport3D simulator writes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConnectivityRecord {
    /// Viewpoint id.
    pub image_id: String,
    /// 4x4 row-major camera pose, z up, metres; position is `pose[3], pose[7], pose[11]`.
    pub pose: Vec<f64>,
    /// Whether the viewpoint is part of the navigation graph.
    pub included: bool,
    /// Visibility of every other record (same length as the file).
    #[serde(default)]
    pub visible: Vec<bool>,
    /// Navigability of every other record (same length as the file).
    pub unobstructed: Vec<bool>,
    /// Camera height above the floor, metres.
    #[serde(default)]
    pub height: Option<f64>,
}

/// Path of the connectivity file of `scan` under a data directory.
pub fn connectivity_path(data_dir: &Path, scan: &str) -> PathBuf {
    data_dir.join("connectivity").join(format!("{scan}_connectivity.json"))
}

/// Reads the records of one connectivity file.
pub fn read_records(path: &Path) -> Result<Vec<ConnectivityRecord>> {
    let bytes = read_file(path)?;
    serde_json::from_slice(&bytes).map_err(|e| Error::json(path, e))
}

/// Writes records in the Matterport3D layout.
pub fn write_records(path: &Path, records: &[ConnectivityRecord]) -> Result<()> {
    let bytes = serde_json::to_vec(records).map_err(|e| Error::json(path, e))?;
    write_file(path, &bytes)
}

/// Reads `connectivity/scans.txt` if present; otherwise lists the `*_connectivity.json`
/// files of the directory (sorted).
pub fn list_scans(data_dir: &Path) -> Result<Vec<String>> {
    let dir = data_dir.join("connectivity");
    let scans_txt = dir.join("scans.txt");
    if scans_txt.exists() {
        let text =
            String::from_utf8(read_file(&scans_txt)?).map_err(|_| Error::invalid(&scans_txt, "not valid UTF-8"))?;
        return Ok(text.lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect());
    }
    let entries = std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))?;
    let mut scans = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(&dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(scan) = name.strip_suffix("_connectivity.json") {
            scans.push(scan.to_string());
        }
    }
    scans.sort();
    Ok(scans)
}

/// Writes `connectivity/scans.txt`.
pub fn write_scan_list(data_dir: &Path, scans: &[String]) -> Result<()> {
    let mut text = scans.join("\n");
    text.push('\n');
    write_file(&data_dir.join("connectivity").join("scans.txt"), text.as_bytes())
}
