//! Checkpoints survive a crash at every step of a save: `vlngpt pretrain` is killed
//! (aborted by the test hook `VLNGPT_CHECKPOINT_FAULT`) inside its second save at each
//! file-system step in turn; afterwards `checkpoints/latest` always names a complete
//! checkpoint at least as new as the first save, and the same command resumes and
//! finishes the run.

use std::path::Path;
use std::process::{Command, Output};

fn pretrain(run: &Path, cache: &Path, fault: Option<&str>) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vlngpt"));
    cmd.args([
        "pretrain",
        "--preset",
        "tiny",
        "--iterations",
        "4",
        "--checkpoint-every",
        "2",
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
    }
    eprintln!("killed inside a save at {killed} different steps");
    assert!(killed >= 8, "only {killed} steps of a save were tried");
}
