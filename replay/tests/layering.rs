//! The wire and replay crates are torch-free: `cargo tree` of `vlngpt-proto` and
//! `vlngpt-replay` holds no tch, torch-sys, hdf5, tokenizers or plotters, and the
//! `vlngpt-replay` binary serves a shard without linking libtorch.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

const HEAVY: [&str; 5] = ["tch", "torch-sys", "hdf5-metno", "tokenizers", "plotters"];

#[test]
fn proto_and_replay_depend_on_nothing_heavy() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    for package in ["vlngpt-proto", "vlngpt-replay"] {
        let out = Command::new(&cargo)
            .args(["tree", "--offline", "--prefix", "none", "-e", "normal,build", "-p", package])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .expect("run cargo tree");
        assert!(out.status.success(), "cargo tree -p {package}: {}", String::from_utf8_lossy(&out.stderr));
        let tree = String::from_utf8_lossy(&out.stdout);
        let crates: Vec<&str> = tree.lines().filter_map(|l| l.split_whitespace().next()).collect();
        assert!(crates.len() > 10, "{tree}");
        for heavy in HEAVY {
            assert!(!crates.contains(&heavy), "{package} depends on {heavy}:\n{tree}");
        }
        assert!(!crates.contains(&"vlngpt-common"), "{package} depends on vlngpt-common");
    }
}

#[test]
fn the_replay_binary_serves_without_libtorch() {
    let bin = env!("CARGO_BIN_EXE_vlngpt-replay");
    if let Ok(out) = Command::new("ldd").arg(bin).output() {
        let libs = String::from_utf8_lossy(&out.stdout);
        assert!(!libs.contains("libtorch") && !libs.contains("libc10"), "{libs}");
    }
    let mut child = Command::new(bin)
        .args(["--listen", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start vlngpt-replay");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout")).read_line(&mut line).expect("read");
    let _ = child.kill();
    let _ = child.wait();
    assert!(line.starts_with("replay shard replay-0 listening on 127.0.0.1:"), "{line}");
}

/// The replay image holds only this binary, so the offline check is part of it too.
#[test]
fn the_replay_binary_verifies_a_segment_directory() {
    let bin = env!("CARGO_BIN_EXE_vlngpt-replay");
    let dir = tempfile::tempdir().expect("tempdir");
    let segments = dir.path().join("segments");
    let d = segments.to_str().expect("utf-8");
    // a real log: the shard opens the directory and starts its first segment
    let mut child = Command::new(bin)
        .args(["--listen", "127.0.0.1:0", "--dir", d])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start vlngpt-replay");
    let mut stdout = BufReader::new(child.stdout.take().expect("stdout"));
    let mut line = String::new();
    while !line.contains("listening on") {
        line.clear();
        assert!(stdout.read_line(&mut line).expect("read") > 0, "the shard exited before listening");
    }
    // the log is opened beside the listener: wait for its first segment
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while std::fs::read_dir(&segments).map_or(true, |mut e| e.next().is_none()) {
        assert!(std::time::Instant::now() < deadline, "no segment in {d}");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    // a clean stop (SIGTERM), so the log is whole
    let _ = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status();
    let _ = child.wait();
    let clean = Command::new(bin).args(["verify", "--dir", d]).output().expect("verify");
    let text = String::from_utf8_lossy(&clean.stdout);
    assert!(clean.status.success(), "{text}{}", String::from_utf8_lossy(&clean.stderr));
    assert!(text.contains(", 0 problem(s)"), "{text}");
    // garbage after the last record: a damaged tail, exit 1 with the offset
    let files: Vec<_> = std::fs::read_dir(&segments).expect("dir").map(|e| e.expect("entry").path()).collect();
    assert!(!files.is_empty(), "the shard wrote a segment");
    for f in &files {
        let mut bytes = std::fs::read(f).expect("read");
        bytes.extend_from_slice(&[0xAB; 64]);
        std::fs::write(f, bytes).expect("write");
    }
    let damaged = Command::new(bin).args(["verify", "--dir", d]).output().expect("verify");
    let text = String::from_utf8_lossy(&damaged.stdout);
    assert_eq!(damaged.status.code(), Some(1), "{text}{}", String::from_utf8_lossy(&damaged.stderr));
    assert!(text.contains("DAMAGED") && text.contains("at byte"), "{text}");
}
