//! Hand-computed metric cases: TL, NE, SR (strict 3 m), OSR, SPL (both variants), nDTW,
//! SDTW and CLS on a line of viewpoints 2 m apart, and the aggregation x100.

use vlngpt_common::metrics::{cls, dtw, ndtw, score_episode, SplLength, Summary};
use vlngpt_tests::{assert_close, scene};

/// v0..v4 on the x axis at 0, 2, 4, 6, 8 m, and v5 3 m beside v2.
fn line() -> std::sync::Arc<vlngpt_common::scene::Scene> {
    scene(
        &[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [4.0, 0.0, 0.0], [6.0, 0.0, 0.0], [8.0, 0.0, 0.0], [4.0, 3.0, 0.0]],
        &[(0, 1), (1, 2), (2, 3), (3, 4), (2, 5)],
    )
}

const REFERENCE: [u32; 3] = [0, 1, 2];

#[test]
fn exact_path_scores_perfectly() {
    let s = line();
    let m = score_episode(&s.paths, "1_0", &[0, 1, 2], &REFERENCE, SplLength::Shortest);
    assert_close(m.trajectory_length, 4.0, 1e-12);
    assert_close(m.nav_error, 0.0, 1e-12);
    assert_eq!((m.success, m.oracle_success), (1.0, 1.0));
    assert_close(m.spl, 1.0, 1e-12);
    assert_close(m.ndtw, 1.0, 1e-12);
    assert_close(m.sdtw, 1.0, 1e-12);
    assert_close(m.cls, 1.0, 1e-12);
    assert_eq!(m.steps, 2);
}

#[test]
fn one_step_past_the_goal() {
    let s = line();
    let pred = [0, 1, 2, 3];
    let m = score_episode(&s.paths, "1_0", &pred, &REFERENCE, SplLength::Shortest);
    assert_close(m.trajectory_length, 6.0, 1e-12);
    assert_close(m.nav_error, 2.0, 1e-12);
    assert_eq!(m.success, 1.0);
    assert_close(m.spl, 4.0 / 6.0, 1e-12);
    // DTW aligns v0-v0, v1-v1, v2-v2, v3-v2: cost 2.
    assert_close(dtw(&s.paths, &pred, &REFERENCE), 2.0, 1e-12);
    assert_close(m.ndtw, (-2.0f64 / 9.0).exp(), 1e-12);
    assert_close(m.ndtw, 0.800_737_402_916_808, 1e-12);
    assert_close(m.sdtw, m.ndtw, 1e-12);
    // coverage 1, EPL 4, LS = 4 / (4 + |4 - 6|)
    assert_close(m.cls, 4.0 / 6.0, 1e-12);
}

#[test]
fn stopping_at_the_start() {
    let s = line();
    let m = score_episode(&s.paths, "1_0", &[0], &REFERENCE, SplLength::Shortest);
    assert_close(m.trajectory_length, 0.0, 1e-12);
    assert_close(m.nav_error, 4.0, 1e-12);
    assert_eq!((m.success, m.oracle_success, m.spl, m.sdtw), (0.0, 0.0, 0.0, 0.0));
    // DTW: v0 against v0, v1, v2 = 0 + 2 + 4.
    assert_close(m.ndtw, (-6.0f64 / 9.0).exp(), 1e-12);
    let coverage = (1.0 + (-2.0f64 / 3.0).exp() + (-4.0f64 / 3.0).exp()) / 3.0;
    assert_close(coverage, 0.592_338_085_7, 1e-9);
    // EPL = 4 * coverage; LS = EPL / (EPL + EPL) = 1/2
    assert_close(m.cls, coverage * 0.5, 1e-12);
    assert_close(cls(&s.paths, &[0], &REFERENCE), 0.296_169_042_9, 1e-9);
}

#[test]
fn success_is_strictly_below_three_metres() {
    let s = line();
    // v5 is exactly 3 m from the goal v2: not a success, but v2 was visited (oracle).
    let m = score_episode(&s.paths, "1_0", &[0, 1, 2, 5], &REFERENCE, SplLength::Shortest);
    assert_close(m.nav_error, 3.0, 1e-12);
    assert_eq!(m.success, 0.0);
    assert_eq!(m.oracle_success, 1.0);
    assert_eq!(m.spl, 0.0);
    assert_eq!(m.sdtw, 0.0);
    // Overshooting to v4: oracle success without success.
    let m = score_episode(&s.paths, "1_1", &[0, 1, 2, 3, 4], &REFERENCE, SplLength::Shortest);
    assert_eq!((m.success, m.oracle_success), (0.0, 1.0));
}

#[test]
fn spl_variants_differ_on_a_detour_reference() {
    // Reference takes a detour v0 -> v1 -> v0 -> v1 -> v2 (length 8), shortest is 4.
    let s = line();
    let reference = [0, 1, 0, 1, 2];
    let official = score_episode(&s.paths, "2_0", &[0, 1, 2], &reference, SplLength::Shortest);
    assert_close(official.spl, 1.0, 1e-12);
    let hamt = score_episode(&s.paths, "2_0", &[0, 1, 2], &reference, SplLength::Reference);
    // HAMT: L = 8, TL = 4: 8 / max(4, 8, 0.01) = 1.
    assert_close(hamt.spl, 1.0, 1e-12);
    let hamt_long = score_episode(&s.paths, "2_0", &[0, 1, 2, 3, 2], &reference, SplLength::Reference);
    assert_close(hamt_long.spl, 8.0 / 8.0, 1e-12);
    let official_long = score_episode(&s.paths, "2_0", &[0, 1, 2, 3, 2], &reference, SplLength::Shortest);
    assert_close(official_long.spl, 4.0 / 8.0, 1e-12);
}

#[test]
fn ndtw_of_identical_paths_is_one_and_decreases_with_deviation() {
    let s = line();
    assert_close(ndtw(&s.paths, &REFERENCE, &REFERENCE), 1.0, 1e-12);
    let near = ndtw(&s.paths, &[0, 1, 2, 3], &REFERENCE);
    let far = ndtw(&s.paths, &[0, 1, 2, 3, 4], &REFERENCE);
    assert!(far < near && near < 1.0);
}

#[test]
fn summary_averages_and_scales_rates() {
    let s = line();
    let a = score_episode(&s.paths, "1_0", &[0, 1, 2], &REFERENCE, SplLength::Shortest);
    let b = score_episode(&s.paths, "1_1", &[0], &REFERENCE, SplLength::Shortest);
    let summary = Summary::from_episodes([&a, &b]);
    assert_eq!(summary.episodes, 2);
    assert_close(summary.sr, 50.0, 1e-12);
    assert_close(summary.tl, 2.0, 1e-12);
    assert_close(summary.ne, 2.0, 1e-12);
    assert_close(summary.ndtw, 100.0 * (1.0 + (-6.0f64 / 9.0).exp()) / 2.0, 1e-9);
}

/// An evaluation in which episode `id_i` succeeds where `successes[i]`.
fn evaluation(ids: &[&str], successes: &[bool]) -> vlngpt_common::metrics::MetricsFile {
    let s = line();
    let episodes: Vec<_> = ids
        .iter()
        .zip(successes)
        .map(|(id, &ok)| {
            score_episode(&s.paths, id, if ok { &[0, 1, 2] } else { &[0] }, &REFERENCE, SplLength::Shortest)
        })
        .collect();
    vlngpt_common::metrics::MetricsFile::new("val_unseen", "line", &episodes)
}

/// Pooling pairs (one per seed) averages each episode over the pairs before the bootstrap:
/// its difference is the mean of the pairs' differences, episodes are matched by id whatever
/// their order, and a pair over other episodes is refused, naming it.
#[test]
fn pooled_comparison_is_the_mean_of_the_pairs() {
    use vlngpt_common::metrics::{paired_comparison, pooled_comparison};
    let ids = ["a", "b", "c", "d"];
    let a1 = evaluation(&ids, &[false, false, true, false]);
    let b1 = evaluation(&ids, &[true, true, true, false]);
    let a2 = evaluation(&ids, &[true, false, true, true]);
    // the same episodes listed in another order
    let b2 = evaluation(&["d", "c", "b", "a"], &[false, true, false, true]);
    let sr = |rows: Vec<(&str, vlngpt_common::stats::PairedDifference)>| {
        rows.into_iter().find(|(n, _)| *n == "SR").map(|(_, d)| d).expect("SR")
    };
    let one = sr(paired_comparison(&a1, &b1).expect("pair 1"));
    let two = sr(paired_comparison(&a2, &b2).expect("pair 2"));
    assert_close(one.difference, 50.0, 1e-9);
    assert_close(two.difference, -25.0, 1e-9);
    let pooled = sr(pooled_comparison(&[(&a1, &b1), (&a2, &b2)]).expect("pooled"));
    assert_close(pooled.difference, 12.5, 1e-9);
    assert_close(pooled.mean_a, 50.0, 1e-9);
    assert_eq!(pooled.episodes, 4);
    assert!(pooled.ci[0] <= pooled.difference && pooled.difference <= pooled.ci[1], "{pooled:?}");
    let other = evaluation(&["a", "b", "c", "e"], &[true, true, true, true]);
    let err = pooled_comparison(&[(&a1, &b1), (&other, &other)]).expect_err("other episodes");
    assert!(err.starts_with("pair 2:") && err.contains("different episode sets"), "{err}");
    assert!(pooled_comparison(&[]).is_err());
}
