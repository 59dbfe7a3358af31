//! Checkpoints survive a crash at every step of a save: `vlngpt pretrain` is killed
//! (aborted by the test hook `VLNGPT_CHECKPOINT_FAULT`) inside its second save at each
//! file-system step in turn; afterwards `checkpoints/latest` always names a complete
//! checkpoint at least as new as the first save, and the same command resumes and
//! finishes the run, with each step once in `metrics.jsonl` and no more checkpoints than
//! `--keep-checkpoints` and the best one.

use std::path::Path;
use std::process::{Command, Output};

fn pretrain(run: &Path, cache: &Path, fault: Option<&str>) -> Output {
    pretrain_with(run, cache, fault, &["--iterations", "4", "--checkpoint-every", "2", "--keep-checkpoints", "1"])
}

fn pretrain_with(run: &Path, cache: &Path, fault: Option<&str>, flags: &[&str]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vlngpt"));
    cmd.args([
        "pretrain",
        "--preset",
        "tiny",
        "--batch-size",
        "8",
        "--encoder",
        "hash",
        "--hash-dim",
        "16",
        "--eval-episodes",
        "4",
        // SAP accuracy only at the end (by default a fifth of the run: every step here)
        "--eval-every",
        "100",
        "--env-train-houses",
        "2",
        "--device",
        "cpu",
        "--if-missing",
        "--run-dir",
        run.to_str().expect("utf-8"),
        "--cache-dir",
        cache.to_str().expect("utf-8"),
    ]);
    cmd.args(flags);
    cmd.env("RUST_LOG", "warn").env_remove("VLNGPT_CHECKPOINT_FAULT");
    if let Some(f) = fault {
        cmd.env("VLNGPT_CHECKPOINT_FAULT", f);
    }
    cmd.output().expect("vlngpt runs")
}

fn latest_step(run: &Path) -> Option<i64> {
    let name = std::fs::read_to_string(run.join("checkpoints/latest")).ok()?;
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoints").join(name.trim()).join("state.json")).ok()?)
            .ok()?;
    assert!(run.join("checkpoints").join(name.trim()).join("model.safetensors").is_file());
    assert!(run.join("checkpoints").join(name.trim()).join("optimizer.safetensors").is_file());
    state["step"].as_i64()
}

/// The steps of `metrics.jsonl`, in file order (every line must be JSON with a step).
fn logged_steps(run: &Path) -> Vec<i64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .expect("metrics.jsonl")
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap_or_else(|e| panic!("{l}: {e}"))["step"]
                .as_i64()
                .expect("step")
        })
        .collect()
}

/// The complete checkpoint directories (`step-*`, not `*.partial`) of a run.
fn checkpoints(run: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .expect("checkpoints/")
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with("step-") && !n.ends_with(".partial"))
        .collect();
    names.sort();
    names
}

/// What `checkpoints/best` names.
fn best(run: &Path) -> Option<String> {
    let text = std::fs::read_to_string(run.join("checkpoints/best")).ok()?;
    let value: serde_json::Value = serde_json::from_str(&text).expect("best is JSON");
    value["checkpoint"].as_str().map(str::to_string)
}

#[test]
fn a_kill_at_any_step_of_a_save_leaves_a_loadable_checkpoint() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cache = tmp.path().join("cache");
    let mut killed = 0;
    for at in 0..20 {
        let run = tmp.path().join(format!("run-{at}"));
        let out = pretrain(&run, &cache, Some(&format!("2:{at}")));
        if out.status.success() {
            // past the last step of a save: nothing was injected
            assert_eq!(latest_step(&run), Some(4));
            break;
        }
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("checkpoint fault injected"), "{err}");
        killed += 1;
        let step = latest_step(&run).unwrap_or_else(|| panic!("killed before step {at}: no loadable checkpoint"));
        assert!(step == 2 || step == 4, "killed before step {at}: latest is step {step}");
        // the same command resumes and finishes the run
        let out = pretrain(&run, &cache, None);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert_eq!(latest_step(&run), Some(4), "killed before step {at}");
        // the same flags ask nothing the resumed checkpoint does not hold
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(!text.contains("warning:"), "{text}");
        // each step logged once, in order, though the killed run had logged steps 3 and 4
        assert_eq!(logged_steps(&run), vec![1, 2, 3, 4], "killed before step {at}");
        // --keep-checkpoints 1: the newest, which the final evaluation made the best
        let kept = checkpoints(&run);
        assert_eq!(kept.len(), 1, "killed before step {at}: {kept:?}");
        assert_eq!(best(&run).as_ref(), kept.last(), "killed before step {at}");
    }
    eprintln!("killed inside a save at {killed} different steps");
    assert!(killed >= 8, "only {killed} steps of a save were tried");
}

/// A run killed between two checkpoints, with a torn last line in `metrics.jsonl`, resumes
/// with each step logged once, in order, and keeps only the newest `--keep-checkpoints`
/// and the best one; `--keep-checkpoints 0` is refused naming the flag.
#[test]
fn a_resumed_pretraining_logs_each_step_once_and_keeps_k_checkpoints() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cache = tmp.path().join("cache");
    let run = tmp.path().join("run");
    let flags = ["--iterations", "8", "--checkpoint-every", "1", "--keep-checkpoints", "2"];
    // killed at the very start of its 6th save (step 6), after logging step 6
    let out = pretrain_with(&run, &cache, Some("6:0"), &flags);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("checkpoint fault injected"));
    assert_eq!(latest_step(&run), Some(5));
    assert_eq!(logged_steps(&run), vec![1, 2, 3, 4, 5, 6]);
    assert_eq!(checkpoints(&run), vec!["step-0000004".to_string(), "step-0000005".into()]);
    // and a line torn by the kill
    let mut f = std::fs::OpenOptions::new().append(true).open(run.join("metrics.jsonl")).expect("open");
    std::io::Write::write_all(&mut f, b"{\"step\": 7, \"lo").expect("append");
    drop(f);
    let out = pretrain_with(&run, &cache, None, &flags);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(logged_steps(&run), (1..=8).collect::<Vec<_>>());
    assert_eq!(checkpoints(&run), vec!["step-0000007".to_string(), "step-0000008".into()]);
    assert_eq!(best(&run).as_deref(), Some("step-0000008"), "the final evaluation is recorded");

    let out = pretrain_with(&tmp.path().join("refused"), &cache, None, &["--keep-checkpoints", "0"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--keep-checkpoints") && err.contains("at least 1"), "{err}");
    assert!(!tmp.path().join("refused").exists(), "refused before anything is written");
}
