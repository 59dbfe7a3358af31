//! `scripts/install.sh`: the installed `vlngpt` runs from another directory with a clean
//! environment (no LD_LIBRARY_PATH, no VLNGPT_* variables): `--version` and `doctor` work,
//! doctor finds libtorch through the installed link and MiniLM at its installed place, and
//! a launcher pointed at a missing libtorch says which variable to set.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn clean<'a>(cmd: &'a mut Command, cwd: &Path) -> &'a mut Command {
    cmd.current_dir(cwd).env_clear().env("PATH", "/usr/bin:/bin").env("HOME", cwd)
}

#[test]
fn the_installed_binary_runs_from_anywhere() {
    let built = Path::new(env!("CARGO_BIN_EXE_vlngpt")).parent().expect("bin dir").to_path_buf();
    assert!(
        built.join("vlngpt-replay").exists(),
        "{} missing: build the workspace (cargo test --workspace builds it)",
        built.join("vlngpt-replay").display()
    );
    let prefix = tempfile::tempdir().expect("prefix");
    let out = Command::new("bash")
        .arg(repo().join("scripts/install.sh"))
        .args(["--prefix"])
        .arg(prefix.path())
        .arg("--from")
        .arg(&built)
        .arg("--link")
        .output()
        .expect("install.sh runs");
    assert!(out.status.success(), "install failed: {}", String::from_utf8_lossy(&out.stderr));
    let vlngpt = prefix.path().join("bin/vlngpt");
    let elsewhere = tempfile::tempdir().expect("cwd");

    let version = clean(&mut Command::new(&vlngpt), elsewhere.path()).arg("--version").output().expect("runs");
    assert!(version.status.success(), "--version: {}", String::from_utf8_lossy(&version.stderr));
    assert!(String::from_utf8_lossy(&version.stdout).contains(env!("CARGO_PKG_VERSION")));

    let doctor = clean(&mut Command::new(&vlngpt), elsewhere.path()).args(["doctor", "--json"]).output().expect("runs");
    assert!(doctor.status.success(), "doctor: {}", String::from_utf8_lossy(&doctor.stderr));
    let report: serde_json::Value = serde_json::from_slice(&doctor.stdout).expect("doctor json");
    let found = |name: &str| {
        report["findings"]
            .as_array()
            .expect("findings")
            .iter()
            .find(|f| f["name"] == name)
            .and_then(|f| f["found"].as_str().map(str::to_string))
    };
    let torch = found("libtorch").expect("libtorch found");
    let linked = std::fs::canonicalize(prefix.path().join("lib/vlngpt/libtorch/lib/libtorch_cpu.so")).expect("link");
    assert_eq!(std::fs::canonicalize(&torch).expect("loaded path"), linked, "loaded through the installed link");
    if repo().join(".venv").exists() {
        let minilm = found("MiniLM sentence encoder").expect("MiniLM found");
        assert!(minilm.starts_with(&*prefix.path().to_string_lossy()), "MiniLM from the install: {minilm}");
    }
    let replay = clean(&mut Command::new(prefix.path().join("bin/vlngpt-replay")), elsewhere.path())
        .arg("--help")
        .output()
        .expect("runs");
    assert!(replay.status.success(), "vlngpt-replay needs no libtorch");

    let missing = clean(&mut Command::new(&vlngpt), elsewhere.path())
        .env("VLNGPT_LIBTORCH", elsewhere.path().join("nothing"))
        .arg("--version")
        .output()
        .expect("runs");
    assert_eq!(missing.status.code(), Some(127));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("VLNGPT_LIBTORCH"));
}
