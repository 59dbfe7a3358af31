//! The `vlngpt` binary end to end: help on every subcommand, generating and checking the
//! embedded environment, baselines and scoring, and agreement with an independent Python
//! transcription of the official R2R scorer on real R2R predictions.

use std::path::Path;
use std::process::{Command, Output};

use vlngpt_tests::r2r_dir;

fn vlngpt(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vlngpt")).args(args).output().expect("vlngpt runs")
}

fn ok(args: &[&str]) -> String {
    let out = vlngpt(args);
    assert!(
        out.status.success(),
        "vlngpt {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).expect("file exists")).expect("valid JSON")
}

#[test]
fn every_subcommand_has_help() {
    for args in [
        vec!["--help"],
        vec!["demo", "--help"],
        vec!["data", "--help"],
        vec!["data", "check", "--help"],
        vec!["data", "gen-embedded", "--help"],
        vec!["eval-preds", "--help"],
        vec!["baseline", "--help"],
        vec!["doctor", "--help"],
        vec!["pretrain", "--help"],
        vec!["eval", "--help"],
        vec!["export", "--help"],
        vec!["features", "build", "--help"],
        vec!["text", "embed", "--help"],
        vec!["replay", "serve", "--help"],
        vec!["learner", "--help"],
        vec!["actor", "--help"],
        vec!["local", "--help"],
    ] {
        let text = ok(&args);
        assert!(text.contains("Usage"), "{args:?}: {text}");
    }
}

/// `--keep-checkpoints` below 1, or not a number, is refused before anything runs, naming
/// the flag, by every command that saves checkpoints in a run directory.
#[test]
fn keep_checkpoints_below_one_is_refused_naming_the_flag() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = dir.path().join("run");
    let run = run.to_str().expect("utf-8");
    for command in [
        vec!["pretrain", "--run-dir", run],
        vec!["learner", "--replay", "http://127.0.0.1:9", "--run-dir", run],
        vec!["local", "--run-dir", run],
    ] {
        for (value, says) in [("0", "at least 1"), ("three", "whole number")] {
            let out = vlngpt(&[command.as_slice(), &["--keep-checkpoints", value]].concat());
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{command:?} {value}: {err}");
            assert!(err.contains("--keep-checkpoints") && err.contains(says), "{command:?} {value}: {err}");
        }
    }
    assert!(!dir.path().join("run").exists(), "refused before anything is written");
}

#[test]
fn doctor_reports_libtorch() {
    let text = ok(&["doctor"]);
    assert!(text.contains("libtorch: linked") && text.contains("[19.0, 22.0, 43.0, 50.0]"), "{text}");
}

#[test]
fn doctor_finds_the_data_directory_named_by_vlngpt_data_dir() {
    let Some(r2r) = r2r_dir() else { return };
    let r2r = r2r.canonicalize().expect("canonical");
    let elsewhere = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_vlngpt"))
        .args(["doctor", "--json"])
        .current_dir(elsewhere.path())
        .env("VLNGPT_DATA_DIR", &r2r)
        .output()
        .expect("runs");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("doctor json");
    let data = report["findings"].as_array().expect("findings").iter().find(|f| f["name"] == "R2R data").expect("R2R");
    let found = data["found"].as_str().unwrap_or_default();
    assert!(found.contains(r2r.to_str().expect("utf-8")), "{data}");
}

#[test]
fn gen_embedded_then_check_baseline_and_score() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let data_s = data.to_str().expect("utf-8 path");
    let text =
        ok(&["data", "gen-embedded", "--out", data_s, "--seed", "3", "--train-houses", "4", "--unseen-houses", "2"]);
    assert!(text.contains("goal diversity"), "{text}");
    let text = ok(&["data", "check", "--data-dir", data_s]);
    assert!(text.contains("check passed") && text.contains("scans: 6"), "{text}");

    let out = dir.path().join("runs");
    let out_s = out.to_str().expect("utf-8 path");
    ok(&["baseline", "--agent", "shortest", "--split", "val_unseen", "--data-dir", data_s, "--out", out_s]);
    let metrics = json(&out.join("val_unseen_shortest_preds.metrics.json"));
    assert_eq!(metrics["summary"]["sr"], 100.0);
    // Scoring the written predictions again gives the same summary.
    let preds = out.join("val_unseen_shortest_preds.json");
    let rescored = dir.path().join("rescored.json");
    ok(&[
        "eval-preds",
        "--data-dir",
        data_s,
        "--split",
        "val_unseen",
        "--preds",
        preds.to_str().expect("utf-8"),
        "--out",
        rescored.to_str().expect("utf-8"),
    ]);
    assert_eq!(json(&rescored)["summary"], metrics["summary"]);
    // Scoring against the wrong split names the missing ids.
    let bad =
        vlngpt(&["eval-preds", "--data-dir", data_s, "--split", "val_seen", "--preds", preds.to_str().expect("utf-8")]);
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("missing") && stderr.contains("instruction ids"), "{stderr}");

    // floor-plan pictures: the shortest-path agent succeeds (✓, its path on the expert's);
    // the random agent drawn against it fails somewhere else
    let viz = dir.path().join("viz");
    let viz_s = viz.to_str().expect("utf-8");
    let printed =
        ok(&["viz", "--data-dir", data_s, "--preds", preds.to_str().expect("utf-8"), "--count", "2", "--out", viz_s]);
    let drawn: Vec<&str> = printed.lines().collect();
    assert_eq!(drawn.len(), 4, "two episodes, PNG and SVG each: {printed}");
    for path in &drawn {
        assert!(std::fs::metadata(path).expect("picture").len() > 2000, "{path}");
    }
    let svg = std::fs::read_to_string(drawn.iter().find(|p| p.ends_with(".svg")).expect("svg")).expect("read svg");
    assert!(svg.contains("✓") && !svg.contains("✗") && svg.contains("expert"), "shortest-path agent succeeds");
    ok(&[
        "baseline",
        "--agent",
        "random",
        "--split",
        "val_unseen",
        "--data-dir",
        data_s,
        "--out",
        out_s,
        "--seed",
        "1",
    ]);
    let random = out.join("val_unseen_random_preds.json");
    let random_metrics = json(&out.join("val_unseen_random_preds.metrics.json"));
    let failed = random_metrics["episodes"]
        .as_array()
        .expect("episodes")
        .iter()
        .find(|e| e["success"].as_f64() == Some(0.0))
        .and_then(|e| e["instr_id"].as_str())
        .expect("a random agent fails somewhere")
        .to_string();
    let printed = ok(&[
        "viz",
        "--data-dir",
        data_s,
        "--preds",
        random.to_str().expect("utf-8"),
        "--compare",
        preds.to_str().expect("utf-8"),
        "--instr-id",
        &failed,
        "--out",
        viz_s,
    ]);
    let svg_path = printed.lines().find(|p| p.ends_with(".svg")).expect("svg");
    let svg = std::fs::read_to_string(svg_path).expect("read svg");
    assert!(svg.contains("✗") && svg.contains("compared run") && svg.contains(&failed), "{svg_path}");
    let unknown =
        vlngpt(&["viz", "--data-dir", data_s, "--preds", random.to_str().expect("utf-8"), "--instr-id", "nope_0"]);
    assert!(!unknown.status.success());
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("no path for instr_id 'nope_0'"));
}

#[test]
fn data_check_fails_on_a_broken_directory_and_names_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::create_dir_all(dir.path().join("connectivity")).expect("mkdir");
    std::fs::create_dir_all(dir.path().join("tasks")).expect("mkdir");
    std::fs::write(dir.path().join("connectivity/xyz_connectivity.json"), "{ nope").expect("write");
    std::fs::write(dir.path().join("tasks/R2R_train.json"), "[]").expect("write");
    let out = vlngpt(&["data", "check", "--data-dir", dir.path().to_str().expect("utf-8")]);
    assert!(!out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("PROBLEM") && text.contains("xyz_connectivity.json"), "{text}");
}

#[test]
fn scores_match_the_official_scorer_on_r2r_random_predictions() {
    let Some(r2r) = r2r_dir() else { return };
    let r2r_s = r2r.to_str().expect("utf-8 path");
    let dir = tempfile::tempdir().expect("tempdir");
    let out_s = dir.path().to_str().expect("utf-8 path");
    ok(&["baseline", "--agent", "random", "--split", "val_unseen", "--data-dir", r2r_s, "--out", out_s, "--seed", "4"]);
    let preds = dir.path().join("val_unseen_random_preds.json");
    let ours = json(&dir.path().join("val_unseen_random_preds.metrics.json"));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/r2r_eval_reference.py");
    let reference =
        Command::new("python3").arg(&script).arg(&r2r).arg("val_unseen").arg(&preds).output().expect("python3 runs");
    assert!(reference.status.success(), "{}", String::from_utf8_lossy(&reference.stderr));
    let reference: serde_json::Value = serde_json::from_slice(&reference.stdout).expect("json");
    let episodes = ours["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 2349);
    let mut successes = 0.0;
    for e in episodes {
        let id = e["instr_id"].as_str().expect("instr_id");
        let r = &reference[id];
        for key in [
            "trajectory_length",
            "nav_error",
            "oracle_error",
            "success",
            "oracle_success",
            "spl",
            "ndtw",
            "sdtw",
            "cls",
        ] {
            let (a, b) = (e[key].as_f64().expect("ours"), r[key].as_f64().expect("reference"));
            assert!((a - b).abs() <= 1e-9 * (1.0 + b.abs()), "{id} {key}: ours {a}, official {b}");
        }
        successes += e["success"].as_f64().expect("success");
    }
    assert!(successes > 0.0, "random agent should succeed sometimes");
}

#[test]
fn pretrain_then_eval_a_checkpoint() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = dir.path().join("run");
    let run_s = run.to_str().expect("utf-8");
    let cache = dir.path().join("cache");
    let cache_s = cache.to_str().expect("utf-8");
    let text = ok(&[
        "pretrain",
        "--preset",
        "tiny",
        "--iterations",
        "30",
        "--batch-size",
        "16",
        // SAP accuracy mid-run and at the end (by default every sixth step here)
        "--eval-every",
        "15",
        "--encoder",
        "hash",
        "--hash-dim",
        "32",
        "--run-dir",
        run_s,
        "--cache-dir",
        cache_s,
        "--device",
        "cpu",
        "--eval-episodes",
        "50",
    ]);
    assert!(text.contains("SAP accuracy val_unseen") && text.contains("val_seen"), "{text}");
    for f in [
        "config.json",
        "metrics.jsonl",
        "learning_curves.png",
        "learning_curves.svg",
        "summary.json",
        "val_unseen_preds.json",
        "checkpoints/latest",
    ] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).expect("metrics");
    assert_eq!(metrics.lines().count(), 30);
    let evaluated: Vec<u64> = metrics
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("json"))
        .filter(|v| v.get("sap_accuracy").is_some())
        .map(|v| v["step"].as_u64().expect("step"))
        .collect();
    assert_eq!(evaluated, vec![15, 30], "SAP accuracy every --eval-every steps and at the end");
    // the final rollouts reach TensorBoard too
    let summary = json(&run.join("summary.json"));
    let events: Vec<_> =
        std::fs::read_dir(run.join("tb")).expect("tb").filter_map(|e| e.ok()).map(|e| e.path()).collect();
    let scalars: Vec<(i64, String, f32)> =
        events.iter().flat_map(|p| vlngpt_learner::tensorboard::read_scalars(p).expect("events")).collect();
    let sr =
        scalars.iter().find(|(step, tag, _)| *step == 30 && tag == "pretrain_eval/val_unseen/sr").expect("final SR");
    let reported = summary["val_unseen"]["rollouts"]["sr"].as_f64().expect("sr");
    assert!((f64::from(sr.2) - reported).abs() < 1e-3, "TensorBoard {} against {reported}", sr.2);
    let out = dir.path().join("eval");
    let text = ok(&[
        "eval",
        "--checkpoint",
        run_s,
        "--split",
        "val_seen",
        "--out",
        out.to_str().expect("utf-8"),
        "--cache-dir",
        cache_s,
        "--device",
        "cpu",
    ]);
    assert!(text.contains("val_seen (step 30)"), "{text}");
    let metrics = json(&out.join("val_seen_preds.metrics.json"));
    assert_eq!(
        metrics["episodes"].as_array().expect("episodes").len(),
        metrics["summary"]["episodes"].as_u64().expect("count") as usize
    );
    // the checkpoint with itself as an ensemble: the mean of equal probabilities acts alike
    let ensemble = dir.path().join("ensemble");
    let text = ok(&[
        "eval",
        "--checkpoint",
        run_s,
        run_s,
        "--split",
        "val_seen",
        "--out",
        ensemble.to_str().expect("utf-8"),
        "--cache-dir",
        cache_s,
        "--device",
        "cpu",
    ]);
    assert!(text.contains("val_seen (ensemble of 2)"), "{text}");
    assert_eq!(json(&ensemble.join("val_seen_preds.metrics.json"))["episodes"], metrics["episodes"]);
    assert_eq!(json(&ensemble.join("ensemble.json")).as_array().map(Vec::len), Some(2));
    let no_out = vlngpt(&["eval", "--checkpoint", run_s, run_s, "--split", "val_seen", "--device", "cpu"]);
    let err = String::from_utf8_lossy(&no_out.stderr);
    assert!(!no_out.status.success() && err.contains("--out"), "{err}");
    // a checkpoint evaluated against other features is refused
    let bad = vlngpt(&[
        "eval",
        "--checkpoint",
        run_s,
        "--split",
        "val_seen",
        "--env-seed",
        "8",
        "--cache-dir",
        cache_s,
        "--device",
        "cpu",
    ]);
    assert!(!bad.status.success());
    // the run exports as a bundle
    let bundle = dir.path().join("bundle");
    let text = ok(&["export", "--checkpoint", run_s, "--out", bundle.to_str().expect("utf-8")]);
    assert!(text.contains("exported") && text.contains("tensors"), "{text}");
    let config = json(&bundle.join("config.json"));
    assert_eq!(config["step"], 30);
    let tensors = json(&bundle.join("tensors.json"));
    assert!(tensors.as_array().expect("list").iter().any(|t| t["name"] == "transformer.h.1.mlp.c_fc.weight"));
    let missing = vlngpt(&["export", "--checkpoint", dir.path().join("nope").to_str().expect("utf-8"), "--out", "x"]);
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(!missing.status.success() && err.contains("nope"), "{err}");
}

/// The opt-in clause attention: trains and evaluates with clause vectors, is recorded in the
/// run's configuration and in the portable export's, and is refused where it cannot apply
/// (no clauses to attend over).
#[test]
fn clause_attention_trains_and_is_refused_where_it_cannot_apply() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cache = dir.path().join("cache");
    let cache_s = cache.to_str().expect("utf-8");
    let run = dir.path().join("run");
    let run_s = run.to_str().expect("utf-8");
    let pretrain = |run: &str, clauses: &[&str]| {
        let mut args = vec![
            "pretrain",
            "--preset",
            "tiny",
            "--iterations",
            "12",
            "--batch-size",
            "8",
            "--encoder",
            "hash",
            "--hash-dim",
            "16",
            "--clause-attention",
            "--run-dir",
            run,
            "--cache-dir",
            cache_s,
            "--device",
            "cpu",
            "--eval-episodes",
            "20",
        ];
        args.extend_from_slice(clauses);
        vlngpt(&args)
    };
    let out = pretrain(run_s, &["--instruction-clauses", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(json(&run.join("config.json"))["train"]["clause_attention"], 2);
    assert!(run.join("val_unseen_preds.metrics.json").exists());
    let lone = dir.path().join("lone");
    let out = pretrain(lone.to_str().expect("utf-8"), &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--instruction-clauses"), "{err}");
    // the bundle carries it (its forward pass is checked against Rust's in tests/tests/export.rs)
    let bundle = dir.path().join("bundle");
    ok(&["export", "--checkpoint", run_s, "--out", bundle.to_str().expect("utf-8")]);
    assert_eq!(json(&bundle.join("config.json"))["policy"]["clause_attention"], 2);
    // an ensemble of policies trained with other text encoders is refused, naming both
    let other = dir.path().join("other");
    let other_s = other.to_str().expect("utf-8");
    ok(&[
        "pretrain",
        "--preset",
        "tiny",
        "--iterations",
        "4",
        "--batch-size",
        "8",
        "--encoder",
        "hash",
        "--hash-dim",
        "8",
        "--run-dir",
        other_s,
        "--cache-dir",
        cache_s,
        "--device",
        "cpu",
        "--eval-episodes",
        "4",
    ]);
    let out = vlngpt(&[
        "eval",
        "--checkpoint",
        run_s,
        other_s,
        "--out",
        dir.path().join("ensemble").to_str().expect("utf-8"),
        "--cache-dir",
        cache_s,
        "--device",
        "cpu",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("text encoders") && err.contains("other"), "{err}");
}

#[test]
fn local_mode_runs_every_stage_and_resumes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = dir.path().join("local");
    let cache = dir.path().join("cache");
    let args = [
        "local",
        "--preset",
        "tiny",
        "--pretrain-iterations",
        "20",
        "--pretrain-eval-every",
        "100",
        "--online-iterations",
        "12",
        "--online-batch-size",
        "8",
        "--publish-every",
        "3",
        "--online-checkpoint-every",
        "4",
        "--online-eval-every",
        "4",
        "--keep-checkpoints",
        "1",
        "--seed-trajectories",
        "30",
        "--eval-episodes",
        "20",
        "--actors",
        "2",
        "--slots",
        "4",
        "--sampler",
        "uniform",
        "--encoder",
        "hash",
        "--hash-dim",
        "32",
        "--device",
        "cpu",
        "--run-dir",
        run.to_str().expect("utf-8"),
        "--cache-dir",
        cache.to_str().expect("utf-8"),
    ];
    let text = ok(&args);
    // the replay sampler, not part of the learner's own settings, is recorded beside them
    assert_eq!(json(&run.join("config.json"))["sampler"], "uniform");
    assert!(text.contains("val_seen pre-trained") && text.contains("val_unseen fine-tuned"), "{text}");
    let summary = json(&run.join("summary.json"));
    assert_eq!(summary["online_steps"], 12);
    assert_eq!(summary["weight_version"], 5);
    assert!(summary["actor_episodes"].as_u64().expect("episodes") > 0);
    for f in [
        "pretrain/baseline.json",
        "pretrain/val_unseen_preds.metrics.json",
        "pretrain/language_blind/val_unseen_preds.metrics.json",
        "online/val_unseen_preds.metrics.json",
        "online/metrics.jsonl",
        "online/eval.jsonl",
        "online/online_curves.png",
        "online/checkpoints/latest",
        // the final evaluations of both stages, recorded as their best checkpoints
        "online/checkpoints/best",
        "pretrain/checkpoints/best",
        "replay-0",
        "replay-1",
    ] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    // the latest online checkpoint, named by the pointer file, holds its online.json
    let latest = std::fs::read_to_string(run.join("online/checkpoints/latest")).expect("pointer");
    assert!(run.join("online/checkpoints").join(latest.trim()).join("online.json").is_file(), "{latest}");
    // and the pre-training state it started from, carried forward unchanged
    let pre_latest = std::fs::read_to_string(run.join("pretrain/checkpoints/latest")).expect("pointer");
    let carried = |dir: std::path::PathBuf| {
        vlngpt_learner::checkpoint::read_pretrain_state(&dir).expect("reads").expect("pretrain.json").config
    };
    assert_eq!(
        carried(run.join("online/checkpoints").join(latest.trim())),
        carried(run.join("pretrain/checkpoints").join(pre_latest.trim()))
    );
    // the online curves start from the initial weights: an evaluation at step 0
    let evals = std::fs::read_to_string(run.join("online/eval.jsonl")).expect("eval.jsonl");
    let steps: Vec<u64> = evals
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("json")["step"].as_u64().expect("step"))
        .collect();
    assert_eq!(steps.first(), Some(&0), "{evals}");
    // --keep-checkpoints 1: the newest online checkpoint and the best by periodic val_unseen
    // SR among those evaluated at their step (4, 8 and, in the final evaluation, 12; a tie
    // keeps the earliest)
    let online_dirs: Vec<String> = std::fs::read_dir(run.join("online/checkpoints"))
        .expect("checkpoints/")
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    let best = json(&run.join("online/checkpoints/best"));
    let name = best["checkpoint"].as_str().expect("name");
    assert!(online_dirs.len() <= 2 && online_dirs.iter().any(|d| d == name), "{online_dirs:?} {best}");
    assert!(online_dirs.iter().any(|d| d == latest.trim()), "{online_dirs:?}");
    let periodic: Vec<(u64, f64)> = evals
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("json"))
        .filter(|e| e["periodic"] == true && e["split"] == "val_unseen" && e["step"].as_u64().is_some_and(|s| s > 0))
        .map(|e| (e["step"].as_u64().expect("step"), e["summary"]["sr"].as_f64().expect("sr")))
        .collect();
    let top = periodic.iter().map(|&(_, sr)| sr).fold(f64::NEG_INFINITY, f64::max);
    let first_top = periodic.iter().find(|&&(_, sr)| sr == top).map(|&(step, _)| step);
    assert_eq!((best["step"].as_u64(), best["sr"].as_f64()), (first_top, Some(top)), "{periodic:?} {best}");
    // every printed SR carries its interval
    assert!(text.contains("SR [95% CI]"), "{text}");
    // paired comparison of pre-trained and fine-tuned on the same episodes
    let pre = run.join("pretrain");
    let fine = run.join("online");
    let cmp_json = dir.path().join("cmp.json");
    let cmp = ok(&[
        "compare",
        pre.to_str().expect("utf-8"),
        fine.to_str().expect("utf-8"),
        "--split",
        "val_unseen",
        "--json",
        cmp_json.to_str().expect("utf-8"),
    ]);
    assert!(cmp.contains("20 episodes paired") && cmp.contains("SR"), "{cmp}");
    let cmp = json(&cmp_json);
    let sr = &cmp["metrics"]["SR"];
    let (lo, hi, d) = (
        sr["ci"][0].as_f64().expect("number"),
        sr["ci"][1].as_f64().expect("number"),
        sr["difference"].as_f64().expect("number"),
    );
    assert!(lo <= d && d <= hi, "{sr}");
    // pairs pooled (one per seed): the same pair twice has the same mean difference
    let (pre_s, fine_s) = (pre.to_str().expect("utf-8"), fine.to_str().expect("utf-8"));
    let pooled = ok(&["compare", pre_s, fine_s, pre_s, fine_s]);
    assert!(pooled.contains("2 pairs pooled"), "{pooled}");
    let sr_row = |out: &str| out.lines().find(|l| l.starts_with("SR ")).map(str::to_string).unwrap_or_default();
    let single = ok(&["compare", pre_s, fine_s]);
    assert_eq!(sr_row(&pooled).split_whitespace().nth(3), sr_row(&single).split_whitespace().nth(3), "{pooled}");
    let odd = vlngpt(&["compare", pre_s, fine_s, pre_s]);
    let err = String::from_utf8_lossy(&odd.stderr);
    assert!(!odd.status.success() && err.contains("has no partner"), "{err}");
    // different splits are refused, naming the difference
    let bad = vlngpt(&[
        "compare",
        pre.join("val_seen_preds.metrics.json").to_str().expect("utf-8"),
        fine.join("val_unseen_preds.metrics.json").to_str().expect("utf-8"),
    ]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("different splits"), "{err}");
    // a report from the run directory
    let report = dir.path().join("report.md");
    let md = ok(&["report", run.to_str().expect("utf-8"), "--out", report.to_str().expect("utf-8")]);
    assert!(md.contains("| val_unseen |") && md.contains("SR language-blind"), "{md}");
    // a sampler other than the default is named with the run's settings
    assert!(md.contains("online sampler \"uniform\""), "{md}");
    assert_eq!(std::fs::read_to_string(&report).expect("report"), md);
    // its pre-training alone: the run's settings and seed, none of the online phase's
    let md = ok(&["report", pre.to_str().expect("utf-8")]);
    let name = format!("{}/pretrain", run.file_name().expect("name").to_string_lossy());
    assert!(md.contains("`: preset \"tiny\"") && md.contains("pretrain_iterations 20"), "{md}");
    assert!(!md.contains("online iterations") && !md.contains("online sampler"), "{md}");
    assert!(md.contains(&format!("| {name} (0) | val_unseen |")), "{md}");
    // the same command again reuses pre-training and resumes the finished learner
    let text = ok(&args);
    assert!(text.contains("reusing the pre-training checkpoint"), "{text}");
    assert!(!text.contains("warning:"), "the same flags take nothing away: {text}");
    assert_eq!(json(&run.join("summary.json"))["online_steps"], 12);
    // the resumed learner evaluated its final checkpoint again: each evaluation is logged
    // once, and each step
    let lines = |file: &str| -> Vec<serde_json::Value> {
        let text = std::fs::read_to_string(run.join("online").join(file)).expect("log");
        text.lines().map(|l| serde_json::from_str(l).expect("json")).collect()
    };
    let evals: Vec<String> =
        lines("eval.jsonl").iter().map(|e| format!("{} {} {}", e["step"], e["split"], e["periodic"])).collect();
    let unique: std::collections::BTreeSet<&String> = evals.iter().collect();
    assert_eq!(unique.len(), evals.len(), "{evals:?}");
    let steps: Vec<u64> = lines("metrics.jsonl").iter().map(|l| l["step"].as_u64().expect("step")).collect();
    assert!(steps.windows(2).all(|w| w[0] < w[1]) && steps.last() == Some(&12), "{steps:?}");
    // a pre-training flag the reused checkpoint was not trained with is named, not taken
    let changed: Vec<&str> = args.iter().copied().chain(["--label-smoothing", "0.1"]).collect();
    let text = ok(&changed);
    assert!(text.contains("warning:") && text.contains("label_smoothing 0.0 (asked: 0.1)"), "{text}");
    let kept = vlngpt_learner::checkpoint::read_pretrain_state(
        &vlngpt_learner::pretrain::latest_checkpoint(&pre).expect("a pre-training checkpoint"),
    )
    .expect("readable")
    .expect("a pre-training state");
    assert_eq!(kept.config.label_smoothing, 0.0);
}

/// R2R's test split has no goals: a checkpoint still rolls out on it goal-blind and writes
/// official-format predictions for every test instruction.
#[test]
fn eval_writes_predictions_for_the_r2r_test_split() {
    let Some(r2r) = r2r_dir() else { return };
    let r2r_s = r2r.to_str().expect("utf-8 path");
    let dir = tempfile::tempdir().expect("tempdir");
    let path = |p: &str| dir.path().join(p).to_str().expect("utf-8").to_string();
    let features = path("geometry.safetensors");
    ok(&["features", "build", "--data-dir", r2r_s, "--source", "geometry", "--encoder", "hash", "--out", &features]);
    // more hops and room kinds apply to objects-ahead only; at least one hop, no negative weight
    for (source, flag, value) in [
        ("geometry", "--ahead-hops", "2"),
        ("objects-ahead", "--ahead-hops", "0"),
        ("objects", "--room-weight", "0.2"),
        ("objects-ahead", "--room-weight", "-1"),
        ("objects-ahead", "--room-weight", "nan"),
        ("objects-ahead", "--room-weight", "inf"),
    ] {
        let out = vlngpt(&[
            "features",
            "build",
            "--data-dir",
            r2r_s,
            "--source",
            source,
            flag,
            value,
            "--encoder",
            "hash",
            "--out",
            &path("refused.safetensors"),
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(flag), "{source} {flag} {value}: {err}");
    }
    let run = path("run");
    let cache = path("cache");
    ok(&[
        "pretrain",
        "--data-dir",
        r2r_s,
        "--features",
        &features,
        "--preset",
        "tiny",
        "--iterations",
        "10",
        "--batch-size",
        "8",
        "--eval-every",
        "100",
        "--encoder",
        "hash",
        "--hash-dim",
        "32",
        "--eval-episodes",
        "10",
        "--device",
        "cpu",
        "--run-dir",
        &run,
        "--cache-dir",
        &cache,
    ]);
    let out = path("test");
    let text = ok(&[
        "eval",
        "--data-dir",
        r2r_s,
        "--features",
        &features,
        "--checkpoint",
        &run,
        "--split",
        "test",
        "--out",
        &out,
        "--cache-dir",
        &cache,
        "--device",
        "cpu",
    ]);
    assert!(text.contains("has no ground truth"), "{text}");
    let preds = json(&dir.path().join("test/test_preds.json"));
    let tasks = json(&r2r.join("tasks/R2R_test.json"));
    let expected: std::collections::BTreeSet<String> = tasks
        .as_array()
        .expect("list")
        .iter()
        .flat_map(|t| {
            let id = t["path_id"].as_u64().expect("path_id");
            (0..t["instructions"].as_array().expect("instructions").len()).map(move |k| format!("{id}_{k}"))
        })
        .collect();
    let got: std::collections::BTreeSet<String> =
        preds.as_array().expect("list").iter().map(|p| p["instr_id"].as_str().expect("instr_id").to_string()).collect();
    assert_eq!(got, expected, "one prediction per test instruction");
    for p in preds.as_array().expect("list").iter().take(50) {
        let t = p["trajectory"].as_array().expect("trajectory");
        assert!(!t.is_empty() && t.len() <= 16, "{p}");
    }
}

/// The opt-in clause match on R2R: object features built with the instructions' own encoder
/// train and evaluate, the setting is recorded in the run's configuration and in the
/// portable export's; without clause vectors, or on features of another kind
/// (geometry), it is refused naming what is missing.
#[test]
fn clause_match_trains_on_object_features_and_is_refused_where_it_cannot_apply() {
    let Some(r2r) = r2r_dir() else { return };
    let r2r_s = r2r.to_str().expect("utf-8 path");
    let dir = tempfile::tempdir().expect("tempdir");
    let path = |p: &str| dir.path().join(p).to_str().expect("utf-8").to_string();
    let (objects, geometry) = (path("objects.safetensors"), path("geometry.safetensors"));
    let encoder = ["--encoder", "hash", "--hash-dim", "16"];
    for (source, out) in [("objects", &objects), ("geometry", &geometry)] {
        let mut args = vec!["features", "build", "--data-dir", r2r_s, "--source", source, "--out", out];
        args.extend_from_slice(&encoder);
        ok(&args);
    }
    let cache = path("cache");
    let pretrain = |features: &str, run: &str, clauses: &[&str]| {
        let mut args = vec![
            "pretrain",
            "--data-dir",
            r2r_s,
            "--features",
            features,
            "--preset",
            "tiny",
            "--iterations",
            "10",
            "--batch-size",
            "8",
            "--eval-every",
            "100",
            "--eval-episodes",
            "10",
            "--clause-match",
            "--device",
            "cpu",
            "--run-dir",
            run,
            "--cache-dir",
            &cache,
        ];
        args.extend_from_slice(&encoder);
        args.extend_from_slice(clauses);
        vlngpt(&args)
    };
    let run = path("run");
    let out = pretrain(&objects, &run, &["--instruction-clauses", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(json(&dir.path().join("run/config.json"))["train"]["clause_match"], 2);
    assert_eq!(json(&dir.path().join("run/config.json"))["policy"]["clause_match"], 2);
    assert!(dir.path().join("run/val_unseen_preds.metrics.json").exists());
    // the bundle carries it (its forward pass is checked against Rust's in tests/tests/export.rs)
    ok(&["export", "--checkpoint", &run, "--out", &path("bundle")]);
    assert_eq!(json(&dir.path().join("bundle/config.json"))["policy"]["clause_match"], 2);
    let out = pretrain(&objects, &path("lone"), &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--instruction-clauses"), "{err}");
    let out = pretrain(&geometry, &path("geometry-run"), &["--instruction-clauses", "2"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("clause_match") && err.contains("geometry"), "{err}");
}

/// A HAMT-style HDF5 file: `[36, 12]` datasets (10 features, then 2 "logit" columns) for
/// every viewpoint of `store` but those in `leave_out`, a group and a dataset that are not
/// features.
fn write_hamt(path: &Path, store: &vlngpt_common::features::FeatureStore, leave_out: usize) {
    let file = hdf5::File::create(path).expect("create h5");
    for (scan, viewpoint) in store.keys().into_iter().skip(leave_out) {
        let row = store.get(&scan, &viewpoint).expect("read").expect("row");
        let wide: Vec<f32> = row.chunks_exact(10).flat_map(|r| r.iter().copied().chain([7.0, 7.0])).collect();
        let ds = file.new_dataset::<f32>().shape([36, 12]).create(format!("{scan}_{viewpoint}").as_str()).expect("ds");
        ds.write_raw(&wide).expect("write");
    }
    file.create_group("extras").expect("group");
    file.new_dataset::<f32>().shape([2]).create("notes").expect("notes").write_raw(&[1.0f32, 2.0]).expect("write");
}

#[test]
fn hamt_features_are_checked_narrowed_and_identified_by_content() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let d = data.to_str().expect("utf-8");
    ok(&["data", "gen-embedded", "--out", d, "--train-houses", "2", "--unseen-houses", "1", "--feature-dim", "10"]);
    let views = vlngpt_common::features::FeatureStore::load(&data.join("features/views.safetensors")).expect("views");

    let partial = dir.path().join("partial.h5");
    write_hamt(&partial, &views, 1);
    let p = partial.to_str().expect("utf-8");
    let out = vlngpt(&["data", "check", "--data-dir", d, "--features", p, "--feature-dim", "10"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "a viewpoint without features fails the check:\n{text}");
    let (scan, vp) = &views.keys()[0];
    assert!(text.contains(&format!("1 of {} viewpoints have no features", views.len())), "{text}");
    assert!(text.contains(&format!("{scan}_{vp}")), "the missing viewpoint is named:\n{text}");
    assert!(text.contains("width 12 in the file, 10 used"), "{text}");
    assert!(text.contains("2 member(s) that are not <scan>_<viewpoint> datasets skipped"), "{text}");

    let full = dir.path().join("full.h5");
    write_hamt(&full, &views, 0);
    let f = full.to_str().expect("utf-8");
    let text = ok(&["data", "check", "--data-dir", d, "--features", f, "--feature-dim", "10"]);
    assert!(text.contains("check passed"), "{text}");

    // the first 10 columns are exactly the features; asking for more than the file has fails
    let narrowed = vlngpt_common::features::FeatureStore::load_with_dim(&full, Some(10)).expect("load");
    assert_eq!(narrowed.get(scan, vp).expect("read"), views.get(scan, vp).expect("read"));
    assert_eq!(narrowed.content_hash(), {
        let mut same = views.clone();
        same.set_metadata("source", "hdf5");
        same.content_hash()
    });
    let err = vlngpt_common::features::FeatureStore::load_with_dim(&full, Some(13)).expect_err("too wide");
    assert!(err.to_string().contains("--feature-dim 13"), "{err}");
    // same shape, one value changed: another identity
    let mut changed = narrowed.clone();
    let mut row = changed.get(scan, vp).expect("read").expect("row").to_vec();
    row[3] += 1.0;
    changed.insert(scan, vp, &row).expect("insert");
    assert_ne!(changed.content_hash(), narrowed.content_hash());
}

/// A replay shard's log lines, written to a file (not a terminal), in `format`.
fn shard_log(format: &str, env: &[(&str, &str)]) -> String {
    let dir = tempfile::tempdir().expect("tempdir");
    let log = dir.path().join("stderr.log");
    let (mut child, _) = vlngpt_tests::spawn_listening(
        Command::new(env!("CARGO_BIN_EXE_vlngpt"))
            .args(["--log-format", format, "replay", "serve", "--listen", "127.0.0.1:0", "--dir"])
            .arg(dir.path().join("shard"))
            .envs(env.iter().copied())
            .env_remove("RUST_LOG")
            .stderr(std::fs::File::create(&log).expect("log file")),
    );
    // SIGTERM: the shard logs its shutdown and exits
    Command::new("kill").arg(child.id().to_string()).status().expect("kill");
    child.wait().expect("exits");
    std::fs::read_to_string(&log).expect("log")
}

#[test]
fn logs_are_plain_off_a_terminal_and_json_when_asked() {
    let text = shard_log("text", &[]);
    assert!(text.contains("replay shard opened") && text.contains("replay shard stopped"), "{text}");
    assert!(!text.contains('\u{1b}'), "colour codes in a log file:\n{text}");
    let json = shard_log("json", &[("NO_COLOR", "1")]);
    let lines: Vec<serde_json::Value> = json
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not one JSON object a line ({e}): {l}")))
        .collect();
    assert!(lines.len() >= 3, "{json}");
    let opened = lines.iter().find(|v| v["fields"]["message"] == "replay shard opened").expect("opened line");
    assert_eq!(opened["level"], "INFO");
    assert_eq!(opened["fields"]["shard"], "replay-0", "{opened}");
    assert!(opened["timestamp"].is_string() && opened["target"].is_string(), "{opened}");
    let bad = vlngpt(&["--log-format", "yaml", "doctor"]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--log-format"));
}
