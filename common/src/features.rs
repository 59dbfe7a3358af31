//! The feature store: one `[36, D]` f32 matrix of observation features per
//! (scan, viewpoint), the 36 views in R2R order.
//!
//! Two on-disk formats:
//! - the project's own, safetensors with one `[36, D]` F32 tensor per viewpoint named
//!   `<scan>_<viewpoint>` and metadata (`format = vlngpt-features`, `source`, `dim`), which
//!   Python reads with `safetensors.safe_open` and no code of ours;
//! - HAMT's HDF5 files (datasets `<scan>_<viewpoint>` of shape `[36, >= D]`), read-only,
//!   taking the first D columns (HAMT's `[36, 1768]` files carry logits after 768; pick D
//!   with `--feature-dim`). Members that are not such datasets (groups, other names) are
//!   skipped and counted; only the D columns kept are held in memory, one dataset read at
//!   a time.
//!
//! A store's identity ([`FeatureStore::content_hash`]) covers its keys and every value, so
//! two files of the same shape but different contents are told apart.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::error::{read_file, Error, Result};
use crate::f32_safetensors::{f32_values, write_f32_tensors};
use crate::geometry::NUM_VIEWS;

/// Value of the `format` metadata key of our feature files.
pub const FEATURE_FORMAT: &str = "vlngpt-features";

/// Observation features of a set of viewpoints.
#[derive(Debug, Clone, Default)]
pub struct FeatureStore {
    dim: usize,
    rows: HashMap<String, HashMap<String, usize>>,
    data: Vec<f32>,
    metadata: BTreeMap<String, String>,
}

impl FeatureStore {
    /// An empty store of `[36, dim]` matrices.
    pub fn new(dim: usize) -> Self {
        Self { dim, ..Self::default() }
    }

    /// Feature width D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of viewpoints.
    pub fn len(&self) -> usize {
        self.data.len() / (NUM_VIEWS * self.dim.max(1))
    }

    /// Whether the store is empty.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Free-form metadata (source, encoder, seed...).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Bytes the store holds in memory (values and keys).
    pub fn resident_bytes(&self) -> usize {
        let keys: usize =
            self.rows.iter().map(|(s, vps)| s.len() + vps.keys().map(|v| v.len() + 48).sum::<usize>()).sum();
        self.data.len() * std::mem::size_of::<f32>() + keys
    }

    /// A 64-bit hash of the keys and values, in key order: FNV-1a over each key and the
    /// CRC-32 of its row (fast enough for a gigabyte of features).
    pub fn content_hash(&self) -> u64 {
        let mut h = crate::fingerprint::Fnv1a::new();
        h.field(&(self.dim as u64).to_le_bytes());
        for (scan, viewpoint) in self.keys() {
            h.field(scan.as_bytes()).field(viewpoint.as_bytes());
            let row = self.get(&scan, &viewpoint).unwrap_or_default();
            let bytes: Vec<u8> = row.iter().flat_map(|v| v.to_le_bytes()).collect();
            h.update(&crc32fast::hash(&bytes).to_le_bytes());
        }
        h.finish()
    }

    /// Keeps the first `dim` columns of every matrix (`dim` at most the current width);
    /// the error says why not.
    pub fn truncate_columns(&mut self, dim: usize) -> std::result::Result<(), String> {
        if dim == 0 || dim > self.dim {
            return Err(format!("--feature-dim {dim}: the features are {} wide", self.dim));
        }
        if dim == self.dim {
            return Ok(());
        }
        self.data = first_columns(&self.data, self.dim, dim);
        self.dim = dim;
        Ok(())
    }

    /// Sets a metadata entry.
    pub fn set_metadata(&mut self, key: &str, value: &str) {
        self.metadata.insert(key.to_string(), value.to_string());
    }

    /// Adds (or replaces) the `[36, D]` features of a viewpoint.
    pub fn insert(&mut self, scan: &str, viewpoint: &str, features: &[f32]) -> Result<()> {
        if features.len() != NUM_VIEWS * self.dim {
            return Err(Error::features(
                "<memory>",
                format!(
                    "{scan}_{viewpoint}: {} values, expected 36 x {} = {}",
                    features.len(),
                    self.dim,
                    NUM_VIEWS * self.dim
                ),
            ));
        }
        let next = self.len();
        let row = *self.rows.entry(scan.to_string()).or_default().entry(viewpoint.to_string()).or_insert(next);
        if row == next {
            self.data.extend_from_slice(features);
        } else {
            let width = NUM_VIEWS * self.dim;
            self.data[row * width..(row + 1) * width].copy_from_slice(features);
        }
        Ok(())
    }

    /// The `[36, D]` features of a viewpoint, row-major.
    pub fn get(&self, scan: &str, viewpoint: &str) -> Option<&[f32]> {
        let row = *self.rows.get(scan)?.get(viewpoint)?;
        let width = NUM_VIEWS * self.dim;
        Some(&self.data[row * width..(row + 1) * width])
    }

    /// Every (scan, viewpoint) key, sorted.
    pub fn keys(&self) -> Vec<(String, String)> {
        let mut keys: Vec<(String, String)> =
            self.rows.iter().flat_map(|(s, vps)| vps.keys().map(move |v| (s.clone(), v.clone()))).collect();
        keys.sort();
        keys
    }

    /// Writes the store as safetensors.
    pub fn save_safetensors(&self, path: &Path) -> Result<()> {
        let tensors: Vec<(String, Vec<usize>, &[f32])> = self
            .keys()
            .into_iter()
            .map(|(scan, viewpoint)| {
                let values = self.get(&scan, &viewpoint).unwrap_or_default();
                (format!("{scan}_{viewpoint}"), vec![NUM_VIEWS, self.dim], values)
            })
            .collect();
        let mut metadata: HashMap<String, String> = self.metadata.clone().into_iter().collect();
        metadata.insert("format".into(), FEATURE_FORMAT.into());
        metadata.insert("dim".into(), self.dim.to_string());
        write_f32_tensors(path, &tensors, metadata)
    }

    /// Reads a safetensors feature file (tensors `<scan>_<viewpoint>`, `[36, D]` F32).
    pub fn load_safetensors(path: &Path) -> Result<Self> {
        let bytes = read_file(path)?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| Error::features(path, format!("not a safetensors file: {e}")))?;
        let tensors = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| Error::features(path, format!("not a safetensors file: {e}")))?;
        let metadata: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .filter(|(k, _)| k != "format" && k != "dim")
            .collect();
        let mut names: Vec<String> = tensors.names().into_iter().map(|n| n.to_string()).collect();
        names.sort();
        let mut store: Option<FeatureStore> = None;
        for name in names {
            let view = tensors.tensor(&name).map_err(|e| Error::features(path, format!("tensor {name}: {e}")))?;
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(Error::features(path, format!("tensor {name}: dtype {:?}, expected F32", view.dtype())));
            }
            let shape = view.shape();
            if shape.len() != 2 || shape[0] != NUM_VIEWS || shape[1] == 0 {
                return Err(Error::features(path, format!("tensor {name}: shape {shape:?}, expected [36, D]")));
            }
            let store = store.get_or_insert_with(|| FeatureStore::new(shape[1]));
            if shape[1] != store.dim {
                return Err(Error::features(
                    path,
                    format!("tensor {name}: width {}, other tensors have {}", shape[1], store.dim),
                ));
            }
            let (scan, viewpoint) = split_key(&name)
                .ok_or_else(|| Error::features(path, format!("tensor name '{name}' is not <scan>_<viewpoint>")))?;
            let values = f32_values(&view);
            store.insert(scan, viewpoint, &values)?;
        }
        let mut store = store.ok_or_else(|| Error::features(path, "the file holds no tensors"))?;
        store.metadata = metadata;
        Ok(store)
    }

    /// Reads a HAMT-style HDF5 file: datasets `<scan>_<viewpoint>`, shape `[36, >= dim]`;
    /// `dim` defaults to the width of the first dataset.
    pub fn load_hdf5(path: &Path, dim: Option<usize>) -> Result<Self> {
        if !path.exists() {
            return Err(Error::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "no such file")));
        }
        let h5 = |e: hdf5::Error| Error::features(path, e.to_string());
        // Readers take no file lock: feature files are read-only inputs, often on shared or
        // network filesystems where HDF5's locks fail, and a lock inherited by a child process
        // (any fork while a writer had the file open) would otherwise block the read.
        let file = hdf5::File::with_options().with_fapl(|fapl| fapl.file_locking(false)).open(path).map_err(h5)?;
        let mut names = file.member_names().map_err(h5)?;
        names.sort();
        let mut store: Option<FeatureStore> = None;
        let mut skipped = Vec::new();
        let mut file_width = 0;
        for name in names {
            // groups, links to nothing and anything not named <scan>_<viewpoint> are not
            // features: skipped and counted, never fatal
            let Some((scan, viewpoint)) = split_key(&name) else {
                skipped.push(name);
                continue;
            };
            let Ok(dataset) = file.dataset(&name) else {
                skipped.push(name);
                continue;
            };
            let shape = dataset.shape();
            if shape.len() != 2 || shape[0] != NUM_VIEWS {
                return Err(Error::features(path, format!("dataset {name}: shape {shape:?}, expected [36, D]")));
            }
            let width = dim.unwrap_or(shape[1]);
            if width == 0 || shape[1] < width {
                return Err(Error::features(
                    path,
                    format!("dataset {name}: width {} is less than the requested --feature-dim {width}", shape[1]),
                ));
            }
            file_width = file_width.max(shape[1]);
            let store = store.get_or_insert_with(|| FeatureStore::new(width));
            let raw: Vec<f32> =
                dataset.read_raw::<f32>().map_err(|e| Error::features(path, format!("dataset {name}: {e}")))?;
            let values = first_columns(&raw, shape[1], store.dim);
            store.insert(scan, viewpoint, &values)?;
        }
        let mut store = store.ok_or_else(|| Error::features(path, "the file holds no <scan>_<viewpoint> datasets"))?;
        store.set_metadata("source", "hdf5");
        store.set_metadata("file_dim", &file_width.to_string());
        if !skipped.is_empty() {
            tracing::warn!(file = %path.display(), skipped = skipped.len(), first = %skipped[0],
                "members that are not <scan>_<viewpoint> datasets were skipped");
            store.set_metadata("skipped_members", &skipped.len().to_string());
        }
        Ok(store)
    }

    /// Writes the store as a HAMT-style HDF5 file (for interchange and tests).
    pub fn save_hdf5(&self, path: &Path) -> Result<()> {
        let h5 = |e: hdf5::Error| Error::features(path, e.to_string());
        let file = hdf5::File::create(path).map_err(h5)?;
        for (scan, viewpoint) in self.keys() {
            let values = self.get(&scan, &viewpoint).unwrap_or_default();
            let dataset = file
                .new_dataset::<f32>()
                .shape([NUM_VIEWS, self.dim])
                .create(format!("{scan}_{viewpoint}").as_str())
                .map_err(h5)?;
            dataset.write_raw(values).map_err(h5)?;
        }
        Ok(())
    }

    /// Loads a feature file by extension: `.h5`/`.hdf5` as HAMT HDF5, else safetensors.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_with_dim(path, None)
    }

    /// [`FeatureStore::load`] keeping the first `dim` columns (all when `None`); the
    /// file's own width is kept in the `file_dim` metadata entry.
    pub fn load_with_dim(path: &Path, dim: Option<usize>) -> Result<Self> {
        let store = match path.extension().and_then(|e| e.to_str()) {
            Some("h5" | "hdf5") => Self::load_hdf5(path, dim)?,
            _ => {
                let mut s = Self::load_safetensors(path)?;
                s.set_metadata("file_dim", &s.dim().to_string());
                if let Some(d) = dim {
                    s.truncate_columns(d).map_err(|e| Error::features(path, e))?;
                }
                s
            }
        };
        tracing::info!(file = %path.display(), viewpoints = store.len(), dim = store.dim(),
            file_dim = %store.metadata().get("file_dim").cloned().unwrap_or_default(),
            resident_mb = store.resident_bytes() as f64 / 1e6, "view features loaded");
        Ok(store)
    }
}

/// The first `dim` columns of row-major `values` that are `width` wide.
fn first_columns(values: &[f32], width: usize, dim: usize) -> Vec<f32> {
    values.chunks_exact(width).flat_map(|row| row[..dim].iter().copied()).collect()
}

/// Splits `<scan>_<viewpoint>` at the first underscore (scan ids have none).
fn split_key(name: &str) -> Option<(&str, &str)> {
    let (scan, viewpoint) = name.split_once('_')?;
    (!scan.is_empty() && !viewpoint.is_empty()).then_some((scan, viewpoint))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A child process started while a writer had the file open inherits HDF5's lock on it;
    /// reading must still work once the writer has closed the file.
    #[test]
    fn hdf5_reads_while_a_child_holds_the_writers_lock() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("locked.h5");
        let file = hdf5::File::create(&path).expect("create");
        let values = vec![1.5f32; NUM_VIEWS * 2];
        let dataset = file.new_dataset::<f32>().shape([NUM_VIEWS, 2]).create("scan_vp").expect("dataset");
        dataset.write_raw(&values).expect("write");
        let mut child = std::process::Command::new("sleep").arg("5").spawn().expect("spawn sleep");
        drop(dataset);
        drop(file);
        let loaded = FeatureStore::load_hdf5(&path, None);
        child.kill().ok();
        child.wait().ok();
        let store = loaded.expect("read despite the inherited lock");
        assert_eq!(store.get("scan", "vp"), Some(values.as_slice()));
    }
}
