//! Bad input for every loader gets an error that names the file and the problem: missing
//! files, malformed JSON, poses of the wrong length, out-of-range edge indices, asymmetric
//! edges, bad task entries, bad predictions and bad feature files.

use std::path::Path;

use vlngpt_common::connectivity::{connectivity_path, read_records, write_records};
use vlngpt_common::features::FeatureStore;
use vlngpt_common::graph::NavGraph;
use vlngpt_common::metrics::SplLength;
use vlngpt_common::predictions::{read_predictions, score_predictions, Prediction};
use vlngpt_common::r2r::{read_task_file, resolve, Episode};
use vlngpt_common::scene::World;
use vlngpt_tests::{episode, records, scene};

fn err_text<T: std::fmt::Debug>(r: vlngpt_common::Result<T>) -> String {
    r.expect_err("must fail").to_string()
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::create_dir_all(path.parent().expect("has parent")).expect("mkdir");
    std::fs::write(&path, text).expect("write");
    path
}

#[test]
fn connectivity_missing_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = err_text(NavGraph::load(dir.path(), "nosuchscan"));
    assert!(e.contains("nosuchscan_connectivity.json"), "{e}");
}

#[test]
fn connectivity_malformed_json() {
    let dir = tempfile::tempdir().expect("tempdir");
    write(dir.path(), "connectivity/bad_connectivity.json", "[{\"image_id\": \"a\", ");
    let e = err_text(NavGraph::load(dir.path(), "bad"));
    assert!(e.contains("bad_connectivity.json") && e.contains("malformed JSON"), "{e}");
}

#[test]
fn connectivity_pose_of_wrong_length() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut recs = records(&[[0.0; 3], [1.0, 0.0, 0.0]], &[(0, 1)]);
    recs[1].pose.truncate(12);
    write_records(&connectivity_path(dir.path(), "s1"), &recs).expect("write");
    let e = err_text(NavGraph::load(dir.path(), "s1"));
    assert!(e.contains("s1_connectivity.json") && e.contains("record 1") && e.contains("'pose' has 12"), "{e}");
}

#[test]
fn connectivity_edge_index_out_of_range() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut recs = records(&[[0.0; 3], [1.0, 0.0, 0.0]], &[(0, 1)]);
    recs[0].unobstructed.push(true);
    write_records(&connectivity_path(dir.path(), "s2"), &recs).expect("write");
    let e = err_text(NavGraph::load(dir.path(), "s2"));
    assert!(e.contains("s2_connectivity.json") && e.contains("out of range"), "{e}");
}

#[test]
fn connectivity_asymmetric_edge() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut recs = records(&[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], &[(0, 1), (1, 2)]);
    recs[2].unobstructed[1] = false;
    write_records(&connectivity_path(dir.path(), "s3"), &recs).expect("write");
    let e = err_text(NavGraph::load(dir.path(), "s3"));
    assert!(e.contains("s3_connectivity.json") && e.contains("asymmetric edge") && e.contains("record 1 (v1)"), "{e}");
    // the file itself still parses: the problem is found by validation, not the parser
    assert_eq!(read_records(&connectivity_path(dir.path(), "s3")).expect("parses").len(), 3);
}

#[test]
fn world_load_names_the_bad_scan() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_records(&connectivity_path(dir.path(), "good"), &records(&[[0.0; 3], [1.0, 0.0, 0.0]], &[(0, 1)]))
        .expect("write");
    write(dir.path(), "connectivity/broken_connectivity.json", "not json");
    let e = err_text(World::load(dir.path()));
    assert!(e.contains("broken_connectivity.json"), "{e}");
}

#[test]
fn task_file_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing = err_text(read_task_file(&dir.path().join("tasks/R2R_nosplit.json")));
    assert!(missing.contains("R2R_nosplit.json"), "{missing}");
    let malformed = write(dir.path(), "tasks/R2R_a.json", "[{\"scan\": 3}]");
    let e = err_text(read_task_file(&malformed));
    assert!(e.contains("R2R_a.json") && e.contains("malformed JSON"), "{e}");
    let empty_path = write(
        dir.path(),
        "tasks/R2R_b.json",
        r#"[{"scan": "s", "path_id": 9, "path": [], "heading": 0.0, "instructions": ["go"]}]"#,
    );
    let e = err_text(read_task_file(&empty_path));
    assert!(e.contains("R2R_b.json") && e.contains("path_id 9") && e.contains("'path' is empty"), "{e}");
}

#[test]
fn episodes_with_unknown_scan_or_viewpoint_are_rejected_by_name() {
    let s = scene(&[[0.0; 3], [1.0, 0.0, 0.0]], &[(0, 1)]);
    let world = World::from_scenes(vec![]);
    let ep = episode(&s, "5_0", &[0, 1], 0.0).episode.clone();
    let e = err_text(resolve(&world, vec![ep.clone()], Path::new("tasks/R2R_x.json")));
    assert!(e.contains("R2R_x.json") && e.contains("5_0") && e.contains("scan 'test'"), "{e}");
    let records_map = [("test".to_string(), records(&[[0.0; 3], [1.0, 0.0, 0.0]], &[(0, 1)]))].into_iter().collect();
    let world = World::from_records(&records_map).expect("world");
    let bad = Episode { path: vec!["v0".into(), "ghost".into()], ..ep };
    let e = err_text(resolve(&world, vec![bad], Path::new("tasks/R2R_x.json")));
    assert!(e.contains("'ghost'") && e.contains("5_0"), "{e}");
}

#[test]
fn prediction_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let malformed = write(dir.path(), "preds.json", r#"[{"instr_id": "1_0", "trajectory": [["v0", 0.0]]}]"#);
    let e = err_text(read_predictions(&malformed));
    assert!(e.contains("preds.json") && e.contains("malformed JSON"), "{e}");
    let empty = write(dir.path(), "empty.json", r#"[{"instr_id": "1_0", "trajectory": []}]"#);
    let e = err_text(read_predictions(&empty));
    assert!(e.contains("empty.json") && e.contains("1_0"), "{e}");

    let s = scene(&[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], &[(0, 1), (1, 2)]);
    let episodes = vec![episode(&s, "1_0", &[0, 1, 2], 0.0), episode(&s, "1_1", &[0, 1, 2], 0.0)];
    let source = Path::new("preds.json");
    let p = |id: &str, vps: &[&str]| Prediction {
        instr_id: id.into(),
        trajectory: vps.iter().map(|v| (v.to_string(), 0.0, 0.0)).collect(),
    };
    let e = err_text(score_predictions(&episodes, &[p("1_0", &["v0"])], SplLength::Shortest, source));
    assert!(e.contains("missing 1 of 2") && e.contains("1_1"), "{e}");
    let e =
        err_text(score_predictions(&episodes, &[p("1_0", &["v1"]), p("1_1", &["v0"])], SplLength::Shortest, source));
    assert!(e.contains("1_0") && e.contains("starts at 'v1'"), "{e}");
    let e = err_text(score_predictions(
        &episodes,
        &[p("1_0", &["v0", "nowhere"]), p("1_1", &["v0"])],
        SplLength::Shortest,
        source,
    ));
    assert!(e.contains("'nowhere'"), "{e}");
    // Unknown ids are ignored and the first of duplicates counts, as officially.
    let (metrics, report) = score_predictions(
        &episodes,
        &[p("1_0", &["v0", "v1", "v2"]), p("1_0", &["v0"]), p("1_1", &["v0"]), p("9_9", &["v0"])],
        SplLength::Shortest,
        source,
    )
    .expect("scores");
    assert_eq!((report.ignored_duplicates, report.ignored_unknown), (1, 1));
    assert_eq!(metrics[0].success, 1.0);
}

#[test]
fn feature_file_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = err_text(FeatureStore::load_safetensors(&dir.path().join("none.safetensors")));
    assert!(e.contains("none.safetensors"), "{e}");
    let garbage = write(dir.path(), "garbage.safetensors", "definitely not safetensors");
    let e = err_text(FeatureStore::load_safetensors(&garbage));
    assert!(e.contains("garbage.safetensors") && e.contains("not a safetensors file"), "{e}");
    // wrong shape: [35, 4]
    let bytes: Vec<u8> = vec![0u8; 35 * 4 * 4];
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![35, 4], &bytes).expect("view");
    let out = safetensors::serialize([("scan_vp", view)], None).expect("serialize");
    let wrong = dir.path().join("wrong.safetensors");
    std::fs::write(&wrong, out).expect("write");
    let e = err_text(FeatureStore::load_safetensors(&wrong));
    assert!(e.contains("wrong.safetensors") && e.contains("scan_vp") && e.contains("[35, 4]"), "{e}");
    let mut store = FeatureStore::new(4);
    assert!(store.insert("s", "v", &[0.0; 10]).is_err());
    let e = err_text(FeatureStore::load_hdf5(&dir.path().join("none.h5"), None));
    assert!(e.contains("none.h5"), "{e}");
    let not_h5 = write(dir.path(), "not.h5", "plain text");
    let e = err_text(FeatureStore::load_hdf5(&not_h5, None));
    assert!(e.contains("not.h5"), "{e}");
}
