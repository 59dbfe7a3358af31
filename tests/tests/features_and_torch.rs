//! Feature files (our safetensors layout, HAMT's HDF5 layout, read by Python too), angle
//! features, and the libtorch smoke test.

use std::process::Command;

use vlngpt_common::features::FeatureStore;
use vlngpt_common::geometry::{angle_feature, view_angle_features};
use vlngpt_tests::venv_python;

/// The features of a viewpoint, read.
fn row(store: &FeatureStore, scan: &str, viewpoint: &str) -> Option<Vec<f32>> {
    store.get(scan, viewpoint).expect("read").map(|r| r.into_owned())
}

fn sample_store(dim: usize) -> FeatureStore {
    let mut store = FeatureStore::new(dim);
    for (s, scan) in ["scanA", "scanB"].iter().enumerate() {
        for v in 0..3 {
            let values: Vec<f32> = (0..36 * dim).map(|i| (s * 1000 + v * 100) as f32 + i as f32 * 0.5).collect();
            store.insert(scan, &format!("vp{v}abc"), &values).expect("insert");
        }
    }
    store.set_metadata("source", "test");
    store
}

#[test]
fn safetensors_round_trip_keeps_values_and_metadata() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("f.safetensors");
    let store = sample_store(5);
    store.save_safetensors(&path).expect("save");
    let back = FeatureStore::load_safetensors(&path).expect("load");
    assert_eq!(back.dim(), 5);
    assert_eq!(back.len(), 6);
    assert_eq!(back.keys(), store.keys());
    for (scan, vp) in store.keys() {
        assert_eq!(row(&back, &scan, &vp), row(&store, &scan, &vp));
    }
    assert_eq!(back.metadata().get("source").map(String::as_str), Some("test"));
}

#[test]
fn hdf5_round_trip_and_first_columns_of_wider_files() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("f.h5");
    let store = sample_store(6);
    store.save_hdf5(&path).expect("save hdf5");
    let back = FeatureStore::load(&path).expect("load by extension");
    assert_eq!(back.dim(), 6);
    for (scan, vp) in store.keys() {
        assert_eq!(row(&back, &scan, &vp), row(&store, &scan, &vp));
    }
    // HAMT's [36, 768 + 1000] files: readers take the first D columns.
    let narrow = FeatureStore::load_hdf5(&path, Some(4)).expect("first 4 columns");
    let full = row(&store, "scanA", "vp1abc").expect("present");
    let cut = row(&narrow, "scanA", "vp1abc").expect("present");
    for view in 0..36 {
        assert_eq!(&cut[view * 4..view * 4 + 4], &full[view * 6..view * 6 + 4]);
    }
    assert!(FeatureStore::load_hdf5(&path, Some(7)).is_err(), "asking for more columns than stored fails");
}

#[test]
fn python_reads_our_files_and_we_read_h5py_files() {
    let Some(python) = venv_python() else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let ours = dir.path().join("ours.safetensors");
    sample_store(3).save_safetensors(&ours).expect("save");
    let theirs = dir.path().join("hamt.hdf5");
    let script = r#"
import sys, h5py, numpy as np
from safetensors import safe_open
with safe_open(sys.argv[1], framework="numpy") as f:
    assert f.metadata()["format"] == "vlngpt-features", f.metadata()
    t = f.get_tensor("scanB_vp2abc")
    assert t.shape == (36, 3) and t.dtype == np.float32, (t.shape, t.dtype)
    assert t[0, 0] == 1200.0 and t[35, 2] == 1200.0 + 107 * 0.5, t[35]
with h5py.File(sys.argv[2], "w") as h:
    for i in range(2):
        h.create_dataset(f"scanZ_vp{i}", data=np.arange(36 * 10, dtype=np.float32).reshape(36, 10) + i)
print("ok")
"#;
    let out = Command::new(&python).arg("-c").arg(script).arg(&ours).arg(&theirs).output().expect("python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let store = FeatureStore::load_hdf5(&theirs, Some(8)).expect("reads h5py output");
    assert_eq!(store.dim(), 8);
    assert!(store.is_lazy(), "h5py's default layout is read on demand");
    let f = row(&store, "scanZ", "vp1").expect("dataset");
    assert_eq!(f[0], 1.0);
    assert_eq!(f[8], 11.0, "row 1 starts at column 10 of the file");
}

/// HAMT-sized files are not loaded into memory: contiguous f32 datasets are read on
/// demand, with the same values, narrowing and identity as a store held in memory; other
/// layouts (here chunked) are read into memory.
#[test]
fn hdf5_features_are_read_on_demand_with_the_values_and_identity_of_memory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("wide.h5");
    let store = sample_store(40);
    store.save_hdf5(&path).expect("save hdf5");
    let lazy = FeatureStore::load_hdf5(&path, None).expect("load");
    assert!(lazy.is_lazy() && !store.is_lazy());
    assert_eq!(lazy.metadata().get("storage").map(String::as_str), Some("read on demand"));
    assert!(
        lazy.resident_bytes() * 20 < store.resident_bytes(),
        "lazy {} B vs in memory {} B",
        lazy.resident_bytes(),
        store.resident_bytes()
    );
    for (scan, vp) in store.keys() {
        assert_eq!(row(&lazy, &scan, &vp), row(&store, &scan, &vp));
    }
    assert_eq!(lazy.content_hash(), store.content_hash(), "the identity does not depend on the storage");
    assert_eq!(row(&lazy, "scanA", "nope"), None);
    // the first 7 columns, on demand and in memory
    let narrow = FeatureStore::load_hdf5(&path, Some(7)).expect("first 7");
    assert!(narrow.is_lazy());
    let mut in_memory = store.clone();
    in_memory.truncate_columns(7).expect("truncate");
    for (scan, vp) in store.keys() {
        assert_eq!(row(&narrow, &scan, &vp), row(&in_memory, &scan, &vp));
    }
    assert_eq!(narrow.content_hash(), in_memory.content_hash());
    let mut narrowed_later = lazy.clone();
    narrowed_later.truncate_columns(7).expect("truncate a lazy store");
    assert_eq!(narrowed_later.content_hash(), in_memory.content_hash());
    // adding a viewpoint reads the store into memory and keeps every value
    let mut grown = lazy.clone();
    grown.insert("scanC", "vp9abc", &vec![2.5; 36 * 40]).expect("insert");
    assert!(!grown.is_lazy());
    assert_eq!(grown.len(), store.len() + 1);
    assert_eq!(row(&grown, "scanB", "vp2abc"), row(&store, "scanB", "vp2abc"));
    // a chunked dataset has no single offset: read into memory, same values
    let chunked = dir.path().join("chunked.h5");
    {
        let file = hdf5::File::create(&chunked).expect("create");
        for (scan, vp) in store.keys() {
            let values = row(&store, &scan, &vp).expect("row");
            let ds = file
                .new_dataset::<f32>()
                .shape([36, 40])
                .chunk([6, 40])
                .create(format!("{scan}_{vp}").as_str())
                .expect("dataset");
            ds.write_raw(&values).expect("write");
        }
    }
    let from_chunks = FeatureStore::load_hdf5(&chunked, None).expect("load chunked");
    assert!(!from_chunks.is_lazy());
    assert_eq!(from_chunks.content_hash(), store.content_hash());
    // a file cut short after load: reads fail with the file's name, never garbage
    let cut = dir.path().join("cut.h5");
    std::fs::copy(&path, &cut).expect("copy");
    let opened = FeatureStore::load_hdf5(&cut, None).expect("load");
    let len = std::fs::metadata(&cut).expect("meta").len();
    std::fs::OpenOptions::new().write(true).open(&cut).expect("open").set_len(len / 2).expect("truncate");
    let failures = opened.keys().iter().filter(|(s, v)| opened.get(s, v).is_err()).count();
    assert!(failures > 0, "some rows lie past the cut");
    let err = opened.keys().iter().find_map(|(s, v)| opened.get(s, v).err()).expect("an error");
    assert!(err.to_string().contains("cut.h5"), "{err}");
}

#[test]
fn angle_features_follow_hamt() {
    let f = angle_feature(0.3, -0.2, 3);
    assert_eq!(f.len(), 12);
    assert!((f[0] - 0.3f32.sin()).abs() < 1e-6 && (f[3] - 0.2f32.cos()).abs() < 1e-6);
    let views = view_angle_features(std::f64::consts::FRAC_PI_2, 1);
    // view 15 (heading 90 deg, level) relative to an agent facing 90 deg: straight ahead
    assert!((views[15 * 4] - 0.0).abs() < 1e-6 && (views[15 * 4 + 1] - 1.0).abs() < 1e-6);
    // view 0 looks 30 deg down
    assert!((views[2] - (-0.5)).abs() < 1e-6);
}

#[test]
fn libtorch_is_linked_and_computes() {
    let info = vlngpt_policy::torch_check::torch_info().expect("libtorch works");
    assert_eq!(info.matmul_check, vec![19.0, 22.0, 43.0, 50.0]);
    assert!(info.cpu_threads >= 1);
}
