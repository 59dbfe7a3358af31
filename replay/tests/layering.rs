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
