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
//!   skipped and counted.
//!
//! HDF5 files whose datasets are stored contiguously as uncompressed little-endian f32 (what
//! h5py writes by default, and HAMT's files) are read lazily: the store keeps each
//! dataset's byte offset and reads the D columns of a viewpoint with positional reads when
//! it is asked for them, so a multi-gigabyte file costs only its keys in memory (the
//! kernel's page cache does the caching). Other layouts (chunked, compressed, other types)
//! are read into memory, the D kept columns only, one dataset at a time.
//! [`FeatureStore::resident_bytes`] says which it is.
//!
//! A store's identity ([`FeatureStore::content_hash`]) covers its keys and every value, so
//! two files of the same shape but different contents are told apart.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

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
    values: Values,
    metadata: BTreeMap<String, String>,
    /// [`FeatureStore::content_hash`] of a lazily read file, computed while it is checked
    /// at load (and again when narrowed), so that reading it cannot fail later.
    file_hash: Option<u64>,
}

/// Where a store's values are.
#[derive(Debug, Clone)]
enum Values {
    /// Rows of `36 x dim` values, in memory.
    Memory(Vec<f32>),
    /// Rows read on demand: row `r` is `36 x width` little-endian f32 at byte `offsets[r]` of
    /// `file`, of which the first `dim` columns are read.
    File(Arc<LazyFile>),
}

impl Default for Values {
    fn default() -> Self {
        Values::Memory(Vec::new())
    }
}

/// An open feature file read with positional reads.
#[derive(Debug)]
struct LazyFile {
    path: PathBuf,
    file: std::fs::File,
    width: usize,
    offsets: Vec<u64>,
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
        match &self.values {
            Values::Memory(data) => data.len() / (NUM_VIEWS * self.dim.max(1)),
            Values::File(f) => f.offsets.len(),
        }
    }

    /// Whether the store is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether values are read from the file on demand instead of held in memory.
    pub fn is_lazy(&self) -> bool {
        matches!(self.values, Values::File(_))
    }

    /// Free-form metadata (source, encoder, seed...).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Bytes the store holds in memory: keys, and values or (for a lazily read file) one
    /// offset per viewpoint.
    pub fn resident_bytes(&self) -> usize {
        let keys: usize =
            self.rows.iter().map(|(s, vps)| s.len() + vps.keys().map(|v| v.len() + 48).sum::<usize>()).sum();
        keys + match &self.values {
            Values::Memory(data) => data.len() * std::mem::size_of::<f32>(),
            Values::File(f) => f.offsets.len() * std::mem::size_of::<u64>(),
        }
    }

    /// A 64-bit hash of the keys and values, in key order: FNV-1a over each key and the
    /// CRC-32 of its row (fast enough for a gigabyte of features). The same for the same
    /// keys and values however they are stored.
    pub fn content_hash(&self) -> u64 {
        match self.file_hash {
            Some(hash) => hash,
            // rows in memory cannot fail to read
            None => self.hash_rows().unwrap_or_default(),
        }
    }

    fn hash_rows(&self) -> Result<u64> {
        let mut h = crate::fingerprint::Fnv1a::new();
        h.field(&(self.dim as u64).to_le_bytes());
        for (scan, viewpoint) in self.keys() {
            h.field(scan.as_bytes()).field(viewpoint.as_bytes());
            let row = self.get(&scan, &viewpoint)?.unwrap_or_default();
            let bytes: Vec<u8> = row.iter().flat_map(|v| v.to_le_bytes()).collect();
            h.update(&crc32fast::hash(&bytes).to_le_bytes());
        }
        Ok(h.finish())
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
        if self.is_lazy() {
            // a lazily read file is narrowed by reading fewer columns; the identity changes
            // with it, and nothing changes when the file cannot be read
            let wide = self.dim;
            self.dim = dim;
            match self.hash_rows() {
                Ok(hash) => self.file_hash = Some(hash),
                Err(e) => {
                    self.dim = wide;
                    return Err(e.to_string());
                }
            }
            return Ok(());
        }
        if let Values::Memory(data) = &mut self.values {
            *data = first_columns(data, self.dim, dim);
        }
        self.dim = dim;
        Ok(())
    }

    /// Sets a metadata entry.
    pub fn set_metadata(&mut self, key: &str, value: &str) {
        self.metadata.insert(key.to_string(), value.to_string());
    }

    /// Adds (or replaces) the `[36, D]` features of a viewpoint. A lazily read store is
    /// read into memory first.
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
        if self.is_lazy() {
            let mut data = vec![0.0; self.len() * NUM_VIEWS * self.dim];
            let width = NUM_VIEWS * self.dim;
            for vps in self.rows.values() {
                for &row in vps.values() {
                    self.read_row(row, &mut data[row * width..(row + 1) * width])?;
                }
            }
            self.values = Values::Memory(data);
            self.file_hash = None;
        }
        let next = self.len();
        let row = *self.rows.entry(scan.to_string()).or_default().entry(viewpoint.to_string()).or_insert(next);
        let Values::Memory(data) = &mut self.values else { unreachable!("read into memory above") };
        if row == next {
            data.extend_from_slice(features);
        } else {
            let width = NUM_VIEWS * self.dim;
            data[row * width..(row + 1) * width].copy_from_slice(features);
        }
        Ok(())
    }

    /// Whether the store has features for a viewpoint (nothing is read).
    pub fn contains(&self, scan: &str, viewpoint: &str) -> bool {
        self.rows.get(scan).is_some_and(|vps| vps.contains_key(viewpoint))
    }

    /// The `[36, D]` features of a viewpoint, row-major; `None` for a viewpoint the store
    /// does not have. Only a lazily read file can fail (an I/O error, naming the file).
    pub fn get(&self, scan: &str, viewpoint: &str) -> Result<Option<Cow<'_, [f32]>>> {
        let Some(&row) = self.rows.get(scan).and_then(|vps| vps.get(viewpoint)) else { return Ok(None) };
        let width = NUM_VIEWS * self.dim;
        match &self.values {
            Values::Memory(data) => Ok(Some(Cow::Borrowed(&data[row * width..(row + 1) * width]))),
            Values::File(_) => {
                let mut out = vec![0.0; width];
                self.read_row(row, &mut out)?;
                Ok(Some(Cow::Owned(out)))
            }
        }
    }

    /// Reads row `row` of a lazily read file into `out` (`36 x dim` values).
    fn read_row(&self, row: usize, out: &mut [f32]) -> Result<()> {
        let Values::File(f) = &self.values else { unreachable!("only lazily read stores read rows") };
        let base = f.offsets[row];
        let dim = self.dim;
        let mut bytes = vec![0u8; if dim == f.width { NUM_VIEWS * dim * 4 } else { dim * 4 }];
        let views: Vec<(u64, std::ops::Range<usize>)> = if dim == f.width {
            vec![(base, 0..NUM_VIEWS * dim)]
        } else {
            (0..NUM_VIEWS).map(|v| (base + (v * f.width * 4) as u64, v * dim..(v + 1) * dim)).collect()
        };
        for (offset, range) in views {
            f.file.read_exact_at(&mut bytes, offset).map_err(|e| Error::io(&f.path, e))?;
            for (dst, src) in out[range].iter_mut().zip(bytes.chunks_exact(4)) {
                *dst = f32::from_le_bytes([src[0], src[1], src[2], src[3]]);
            }
        }
        Ok(())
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
        let rows: Vec<(String, Cow<'_, [f32]>)> = self
            .keys()
            .into_iter()
            .map(|(scan, viewpoint)| {
                let values = self.get(&scan, &viewpoint)?.unwrap_or_default();
                Ok((format!("{scan}_{viewpoint}"), values))
            })
            .collect::<Result<_>>()?;
        let tensors: Vec<(String, Vec<usize>, &[f32])> =
            rows.iter().map(|(name, values)| (name.clone(), vec![NUM_VIEWS, self.dim], values.as_ref())).collect();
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
        // first the layout of every feature dataset, then either offsets or the values
        let mut datasets = Vec::new();
        let mut skipped = Vec::new();
        let mut file_width = 0;
        let mut width = None;
        let mut contiguous = true;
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
            let kept = *width.get_or_insert(dim.unwrap_or(shape[1]));
            if kept == 0 || shape[1] < kept {
                return Err(Error::features(
                    path,
                    format!("dataset {name}: width {} is less than the requested --feature-dim {kept}", shape[1]),
                ));
            }
            file_width = file_width.max(shape[1]);
            let offset = dataset.offset().filter(|_| dataset.filters().is_empty() && is_f32_le(&dataset));
            contiguous &= offset.is_some();
            datasets.push((scan.to_string(), viewpoint.to_string(), shape[1], offset, dataset));
        }
        let width = width.ok_or_else(|| Error::features(path, "the file holds no <scan>_<viewpoint> datasets"))?;
        let mut store = FeatureStore::new(width);
        let uniform = datasets.iter().all(|d| d.2 == file_width);
        if contiguous && uniform && !lazy_disabled() {
            let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
            let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
            let mut offsets = Vec::with_capacity(datasets.len());
            for (scan, viewpoint, _, offset, _) in &datasets {
                let offset = offset.expect("checked contiguous");
                if offset + (NUM_VIEWS * file_width * 4) as u64 > len {
                    return Err(Error::features(
                        path,
                        format!("dataset {scan}_{viewpoint} ends past the end of the file"),
                    ));
                }
                let row = offsets.len();
                store.rows.entry(scan.clone()).or_default().insert(viewpoint.clone(), row);
                offsets.push(offset);
            }
            store.values =
                Values::File(Arc::new(LazyFile { path: path.to_path_buf(), file, width: file_width, offsets }));
            // reads every kept value once: an unreadable file fails here, not in training
            store.file_hash = Some(store.hash_rows()?);
        } else {
            for (scan, viewpoint, w, _, dataset) in &datasets {
                let raw: Vec<f32> = dataset
                    .read_raw::<f32>()
                    .map_err(|e| Error::features(path, format!("dataset {scan}_{viewpoint}: {e}")))?;
                store.insert(scan, viewpoint, &first_columns(&raw, *w, width))?;
            }
        }
        store.set_metadata("source", "hdf5");
        store.set_metadata("file_dim", &file_width.to_string());
        store.set_metadata("storage", if store.is_lazy() { "read on demand" } else { "in memory" });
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
            let values = self.get(&scan, &viewpoint)?.unwrap_or_default();
            let dataset = file
                .new_dataset::<f32>()
                .shape([NUM_VIEWS, self.dim])
                .create(format!("{scan}_{viewpoint}").as_str())
                .map_err(h5)?;
            dataset.write_raw(&values).map_err(h5)?;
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

/// Whether a dataset's values are little-endian f32 on disk (what a lazy read decodes).
fn is_f32_le(dataset: &hdf5::Dataset) -> bool {
    let Ok(dtype) = dataset.dtype() else { return false };
    matches!(dtype.to_descriptor(), Ok(hdf5::types::TypeDescriptor::Float(hdf5::types::FloatSize::U4)))
        && dtype.byte_order() == hdf5::datatype::ByteOrder::LittleEndian
}

/// `VLNGPT_FEATURES_IN_MEMORY=1` reads feature files into memory even where they could be
/// read on demand (for files on storage too slow for random reads).
fn lazy_disabled() -> bool {
    std::env::var("VLNGPT_FEATURES_IN_MEMORY").is_ok_and(|v| v == "1")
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
        assert_eq!(store.get("scan", "vp").expect("read").as_deref(), Some(values.as_slice()));
    }
}
