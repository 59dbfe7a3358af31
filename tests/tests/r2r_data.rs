//! Against the real R2R data in ../shared/data/r2r (required when CI=true): loading all
//! 90 scans, the task files and their expansion, reference path lengths, candidate
//! geometry, the shortest agent, and the data check.

use std::sync::OnceLock;

use vlngpt_common::agents::{run_baseline, Baseline};
use vlngpt_common::check::{check_data_dir, DISTANCE_TOLERANCE};
use vlngpt_common::dataset::NavData;
use vlngpt_common::geometry::{view_heading, wrap_signed, NUM_VIEWS, VIEW_STEP};
use vlngpt_common::metrics::Summary;
use vlngpt_common::sim::SimConfig;
use vlngpt_tests::r2r_dir;

fn data() -> Option<&'static NavData> {
    static DATA: OnceLock<Option<NavData>> = OnceLock::new();
    DATA.get_or_init(|| r2r_dir().map(|dir| NavData::load_dir(&dir).expect("the R2R reference data loads"))).as_ref()
}

#[test]
fn loads_all_scans_and_splits_with_documented_sizes() {
    let Some(data) = data() else { return };
    assert_eq!(data.world.len(), 90);
    let viewpoints: usize = data.world.scenes().map(|s| s.graph.len()).sum();
    assert_eq!(viewpoints, 10_567);
    for (split, paths, instructions) in
        [("train", 4675, 14_039), ("val_seen", 340, 1021), ("val_unseen", 783, 2349), ("test", 1391, 4173)]
    {
        let p = data.paths(split).expect("split present");
        assert_eq!(p.len(), paths, "{split} paths");
        let episodes = data.episodes(split).expect("episodes resolve");
        assert_eq!(episodes.len(), instructions, "{split} instructions");
        let first = &episodes[0].episode;
        assert_eq!(first.instr_id, format!("{}_0", first.path_id));
    }
}

#[test]
fn reference_path_lengths_match_their_distance_field() {
    let Some(data) = data() else { return };
    let mut checked = 0;
    let mut exceptions = Vec::new();
    for split in ["train", "val_seen", "val_unseen"] {
        for p in data.paths(split).expect("split") {
            let scene = data.world.scene(&p.scan).expect("scan");
            let nodes = scene.nodes(&p.path).expect("viewpoints resolve");
            let length = scene.paths.path_length(&nodes);
            let distance = p.distance.expect("train/val paths have a distance");
            checked += 1;
            if (length - distance).abs() > DISTANCE_TOLERANCE {
                exceptions.push((split, p.path_id, length, distance));
            }
        }
    }
    assert_eq!(checked, 5798);
    assert_eq!(exceptions.len(), 1, "{exceptions:?}");
    assert_eq!((exceptions[0].0, exceptions[0].1), ("val_seen", 4554));
}

#[test]
fn every_candidate_view_index_is_consistent_with_its_heading() {
    let Some(data) = data() else { return };
    let mut candidates = 0usize;
    for scene in data.world.scenes() {
        for node in 0..scene.graph.len() as u32 {
            for c in scene.candidates_at(node) {
                candidates += 1;
                let view = c.view_index as usize;
                assert!(view < NUM_VIEWS);
                // The heading step of the view is the one nearest to the candidate, and the
                // relative heading seen by an agent facing any discrete heading agrees.
                assert!(wrap_signed(c.heading - view_heading(view)).abs() <= VIEW_STEP / 2.0 + 1e-9);
                for step in 0..12 {
                    let agent = step as f64 * VIEW_STEP;
                    let rel = c.relative_heading(agent);
                    assert!(rel > -std::f64::consts::PI - 1e-12 && rel <= std::f64::consts::PI + 1e-12);
                    assert!(wrap_signed(agent + rel - view_heading(view)).abs() <= VIEW_STEP / 2.0 + 1e-9);
                }
                let level = view / 12;
                let expected_level = ((c.elevation / VIEW_STEP).round() + 1.0).clamp(0.0, 2.0) as usize;
                assert_eq!(level, expected_level, "elevation level of candidate");
                assert!(c.distance > 0.0);
            }
            // every neighbour is exactly one candidate
            assert_eq!(scene.candidates_at(node).len(), scene.graph.neighbours(node).len());
        }
    }
    assert!(candidates > 40_000, "{candidates} candidates");
}

#[test]
fn shortest_agent_scores_sr_100_on_val_unseen_and_val_seen() {
    let Some(data) = data() else { return };
    for split in ["val_unseen", "val_seen"] {
        let episodes = data.episodes(split).expect("episodes");
        let rollouts = run_baseline(&episodes, Baseline::Shortest, SimConfig::default(), 64, 0, false).expect("runs");
        let summary = Summary::from_episodes(&rollouts.metrics);
        assert_eq!(summary.episodes, episodes.len());
        assert_eq!(summary.sr, 100.0, "{split}");
        assert_eq!(summary.ne, 0.0, "{split}");
        assert!(summary.spl > 99.99, "{split}: SPL {}", summary.spl);
        assert!(summary.tl > 9.0 && summary.tl < 11.0, "{split}: TL {}", summary.tl);
    }
}

#[test]
fn stop_agent_matches_published_stop_baseline_shape() {
    let Some(data) = data() else { return };
    let episodes = data.episodes("val_unseen").expect("episodes");
    let rollouts = run_baseline(&episodes, Baseline::Stop, SimConfig::default(), 64, 0, false).expect("runs");
    let s = Summary::from_episodes(&rollouts.metrics);
    assert_eq!(s.tl, 0.0);
    // the mean start-goal distance of val_unseen (R2R reports about 9.4-9.8 m)
    assert!(s.ne > 8.0 && s.ne < 11.0, "NE {}", s.ne);
    assert!(s.sr < 5.0, "SR {}", s.sr);
}

#[test]
fn data_check_passes_on_r2r_and_notes_the_known_exceptions() {
    let Some(dir) = r2r_dir() else { return };
    let report = check_data_dir(&dir);
    assert!(report.ok(), "{:?}", report.problems);
    assert_eq!(report.scans, 90);
    assert!(report.notes.iter().any(|n| n.contains("val_seen") && n.contains("4554")), "{:?}", report.notes);
    let not_shortest: usize = report.splits.iter().map(|s| s.not_shortest).sum();
    assert_eq!(not_shortest, 8, "the README counts 8 non-shortest reference paths");
}
