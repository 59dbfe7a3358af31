//! The per-step JSONL logs of a run directory (`metrics.jsonl`, the online learner's
//! `eval.jsonl`) when a run resumes. A stage appends a line per step (or per evaluation)
//! and checkpoints every so often; killed between two checkpoints, it leaves lines of steps
//! past the checkpoint it resumes from, which it writes again, and possibly a torn last
//! line. [`drop_steps_after`] cuts the file back to the checkpoint before the resumed stage
//! appends, so each step is logged once.

use std::path::Path;

use serde::Deserialize;

use crate::checkpoint::{sync, write_synced};
use crate::error::{Error, Result};

/// What a line's `step` is, when it has one.
#[derive(Deserialize)]
struct StepField {
    #[serde(default)]
    step: Option<f64>,
}

enum Parsed {
    Step(f64),
    NoStep,
    Invalid,
}

fn parse(line: &[u8]) -> Parsed {
    match serde_json::from_slice::<StepField>(line) {
        Ok(StepField { step: Some(step) }) => Parsed::Step(step),
        Ok(_) => Parsed::NoStep,
        Err(_) if serde_json::from_slice::<serde::de::IgnoredAny>(line).is_ok() => Parsed::NoStep,
        Err(_) => Parsed::Invalid,
    }
}

/// Drops from the JSONL file `path` every line whose `step` is above `last_step` (written
/// after the checkpoint a run resumes from) and a torn last line (no trailing newline, not
/// valid JSON); a complete last line that lacks its newline gets one. Other lines, those
/// without a `step` included, are kept as they are. The file is rewritten only when
/// something changes, atomically: into `<name>.tmp`, fsynced, renamed over, the directory
/// fsynced. A missing file stays missing. Returns how many lines were dropped.
pub fn drop_steps_after(path: &Path, last_step: i64) -> Result<usize> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(source) => return Err(Error::Io { path: path.to_path_buf(), source }),
    };
    if bytes.is_empty() {
        return Ok(0);
    }
    let complete = bytes.ends_with(b"\n");
    let mut lines: Vec<&[u8]> = bytes.split(|&b| b == b'\n').collect();
    if complete {
        // the empty piece after the last newline
        lines.pop();
    }
    let last = lines.len() - 1;
    let mut kept = Vec::with_capacity(bytes.len() + 1);
    let mut dropped = 0;
    for (i, line) in lines.into_iter().enumerate() {
        let torn = i == last && !complete;
        let keep = match parse(line) {
            Parsed::Step(step) => step <= last_step as f64,
            Parsed::NoStep => true,
            Parsed::Invalid => !torn,
        };
        if keep {
            kept.extend_from_slice(line);
            kept.push(b'\n');
        } else {
            dropped += 1;
        }
    }
    if kept == bytes {
        return Ok(0);
    }
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = path.with_file_name(format!("{name}.tmp"));
    write_synced(&tmp, &kept)?;
    std::fs::rename(&tmp, path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        sync(dir)?;
    }
    if dropped > 0 {
        tracing::info!(file = %path.display(), lines = dropped, last_step, "dropped log lines past the checkpoint resumed from");
    }
    Ok(dropped)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steps(path: &Path) -> Vec<i64> {
        std::fs::read_to_string(path)
            .expect("read")
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).expect("every line is JSON")["step"]
                    .as_i64()
                    .expect("step")
            })
            .collect()
    }

    #[test]
    fn lines_past_the_step_and_a_torn_last_line_are_dropped() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let path = tmp.path().join("metrics.jsonl");
        let mut text: String = (1..=7).map(|s| format!("{{\"step\":{s},\"loss\":0.5}}\n")).collect();
        text.push_str("{\"step\":8,\"lo");
        std::fs::write(&path, &text).expect("write");
        assert_eq!(drop_steps_after(&path, 4).expect("cut"), 4);
        assert_eq!(steps(&path), vec![1, 2, 3, 4]);
        assert!(!tmp.path().join("metrics.jsonl.tmp").exists(), "the temporary file is renamed over");
        // nothing to drop: the file is left alone
        let before = std::fs::metadata(&path).and_then(|m| m.modified()).expect("mtime");
        assert_eq!(drop_steps_after(&path, 4).expect("cut"), 0);
        assert_eq!(std::fs::metadata(&path).and_then(|m| m.modified()).expect("mtime"), before);
        // a resumed run appends after it: every step once, in order
        let mut f = std::fs::OpenOptions::new().append(true).open(&path).expect("open");
        std::io::Write::write_all(&mut f, b"{\"step\":5}\n{\"step\":6}\n").expect("append");
        assert_eq!(steps(&path), vec![1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn a_complete_last_line_gets_its_newline_and_lines_without_a_step_stay() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let path = tmp.path().join("eval.jsonl");
        std::fs::write(&path, "{\"note\":1}\n{\"step\":0}\nnot json\n{\"step\":3}").expect("write");
        assert_eq!(drop_steps_after(&path, 3).expect("cut"), 0);
        assert_eq!(
            std::fs::read_to_string(&path).expect("read"),
            "{\"note\":1}\n{\"step\":0}\nnot json\n{\"step\":3}\n"
        );
        // a step of -1 keeps no line with a step (a stage that logs its step 0 again)
        assert_eq!(drop_steps_after(&path, -1).expect("cut"), 2);
        assert_eq!(std::fs::read_to_string(&path).expect("read"), "{\"note\":1}\nnot json\n");
        // a missing file stays missing
        assert_eq!(drop_steps_after(&tmp.path().join("none.jsonl"), 0).expect("missing"), 0);
        assert!(!tmp.path().join("none.jsonl").exists());
    }
}
