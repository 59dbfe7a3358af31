//! Checkpoints: a directory with the model weights (`model.safetensors`, the variable
//! names of the model), the optimizer moments (`optimizer.safetensors`), `state.json`
//! (what every reader of the policy needs: step, policy shape, simulator settings, the
//! conditioning return and the identity of the data, features and text encoder) and one
//! file per training stage: `pretrain.json` (the pre-training settings and its sampling
//! generator, [`PretrainState`]) and, in online checkpoints, the learner's `online.json`.
//! Resuming with different data, features or encoder is refused with an error naming
//! what differs. Layout-2 checkpoints (pre-training settings and simulator inside
//! `state.json`) are still read.
//!
//! In a run directory, checkpoints live in `checkpoints/step-NNNNNNN[.k]/` and the text
//! file `checkpoints/latest` names the newest complete one. A save ([`save_in_run`]) is
//! atomic: every file goes into a fresh `*.partial` directory and is fsynced, the directory
//! is fsynced and renamed to a name not used before, and only then is `latest` replaced
//! (written beside, fsynced, renamed over, directory fsynced). Nothing is removed before
//! the new checkpoint is in place, so a crash at any point leaves `latest` naming a
//! complete checkpoint: the new one or the one before.
//!
//! A run keeps the newest K checkpoints ([`DEFAULT_KEPT_CHECKPOINTS`] by default) and the
//! one of the best validation success rate measured so far, which the text file
//! `checkpoints/best` records ([`record_evaluation`], [`BestCheckpoint`]). Pruning runs only
//! after `latest` names the new checkpoint, and never removes the one `latest` names, the
//! best one or a `*.partial` directory; each removed checkpoint is first renamed to
//! `*.pruned`, so a crash while removing it leaves no half-removed directory under a
//! checkpoint's name (the next prune removes what is left of it).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::Tensor;
use vlngpt_policy::config::PolicyConfig;

use crate::error::{Error, Result};
use crate::optim::AdamW;
use vlngpt_common::metrics::Summary;
use vlngpt_common::sim::SimConfig;

use crate::pretrain_config::PretrainConfig;

/// Version of the checkpoint layout.
/// Version 3: the pre-training settings live in `pretrain.json` and the simulator
/// settings in `state.json`. Version 2 (both inside `state.json`) is read and converted.
/// Version 2 introduced returns-to-go that are the episode's outcome held fixed
/// (`vlngpt_common::returns`); version-1 checkpoints were conditioned on reward-decremented
/// returns and are refused.
pub const CHECKPOINT_VERSION: u32 = 3;

/// What a run was trained on; all three must match to resume.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunIdentity {
    /// Data source and a hash of its task files.
    pub data: String,
    /// Feature source, width and count.
    pub features: String,
    /// Text encoder identity.
    pub encoder: String,
}

/// `state.json`: what every stage and every reader of the policy (evaluation, export,
/// the learner, through its weight manifest the actors) needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Layout version.
    pub version: u32,
    /// Optimizer steps taken.
    pub step: i64,
    /// Policy shape.
    pub policy: PolicyConfig,
    /// Simulator settings the policy was trained under (and is evaluated and run under).
    pub sim: SimConfig,
    /// What the run trains on.
    pub identity: RunIdentity,
    /// Return that evaluation rollouts condition on (held fixed; see `vlngpt_common::returns`).
    pub target_return: f32,
}

/// The pre-training stage file of a checkpoint.
pub const PRETRAIN_STATE: &str = "pretrain.json";

/// `pretrain.json`: what resuming pre-training needs beyond `state.json`. Online
/// checkpoints carry their pre-training's file forward unchanged.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PretrainState {
    /// The pre-training settings.
    pub config: PretrainConfig,
    /// The batch-sampling generator.
    pub rng: Pcg64Mcg,
}

impl PretrainState {
    /// The file's bytes, as a stage file for [`save_in_run`].
    pub fn to_stage_file(&self) -> Result<(&'static str, Vec<u8>)> {
        let bytes = serde_json::to_vec_pretty(self)
            .map_err(|e| Error::Checkpoint { path: PRETRAIN_STATE.into(), message: e.to_string() })?;
        Ok((PRETRAIN_STATE, bytes))
    }
}

/// Layout 2's `state.json`: the pre-training settings (with the simulator's inside) and the
/// generator sat beside the policy state.
#[derive(Deserialize)]
struct StateV2 {
    step: i64,
    policy: PolicyConfig,
    train: PretrainConfigV2,
    identity: RunIdentity,
    rng: Pcg64Mcg,
    target_return: f32,
}

/// Layout 2's pre-training settings: today's plus the simulator settings.
#[derive(Deserialize)]
struct PretrainConfigV2 {
    sim: SimConfig,
    #[serde(flatten)]
    config: PretrainConfig,
}

impl StateV2 {
    fn split(self) -> (CheckpointState, PretrainState) {
        let state = CheckpointState {
            version: CHECKPOINT_VERSION,
            step: self.step,
            policy: self.policy,
            sim: self.train.sim,
            identity: self.identity,
            target_return: self.target_return,
        };
        (state, PretrainState { config: self.train.config, rng: self.rng })
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io { path: path.to_path_buf(), source }
}

/// Name of the pointer file (in `checkpoints/`) that names the newest complete checkpoint.
pub const LATEST: &str = "latest";

/// Name of the file (in `checkpoints/`) that records the checkpoint of the best validation
/// success rate measured so far ([`BestCheckpoint`]); pruning never removes that one.
pub const BEST: &str = "best";

/// Checkpoints a run keeps by default besides the best one (`--keep-checkpoints`).
pub const DEFAULT_KEPT_CHECKPOINTS: usize = 3;

/// The validation splits whose success rate selects the best checkpoint, in order of
/// preference: the first one evaluated counts.
pub const SELECTION_SPLITS: [&str; 2] = ["val_unseen", "val_seen"];

/// `checkpoints/best`: the checkpoint of a run with the highest validation success rate
/// measured so far, and what that was measured on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BestCheckpoint {
    /// Its directory name in `checkpoints/`.
    pub checkpoint: String,
    /// Its step.
    pub step: i64,
    /// The split the success rate was measured on (one of [`SELECTION_SPLITS`]).
    pub split: String,
    /// Episodes evaluated.
    pub episodes: usize,
    /// The success rate, percent.
    pub sr: f64,
}

/// Test hook: with `VLNGPT_CHECKPOINT_FAULT=S:N` set, the S-th save of the process
/// (1-based) aborts the process just before its N-th file-system step (0-based), as a
/// crash there would. Used by the fault tests.
pub const FAULT_VARIABLE: &str = "VLNGPT_CHECKPOINT_FAULT";

static SAVES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Where a save stops (tests): by aborting the process, or by returning an error that
/// leaves the disk as a crash at that point would (a save has no cleanup path).
#[derive(Debug, Clone, Copy)]
enum Fault {
    Abort(u64),
    #[cfg_attr(not(test), allow(dead_code))]
    Fail(u64),
}

struct Faults {
    fault: Option<Fault>,
    step: u64,
}

impl Faults {
    fn from_env() -> Self {
        let save = SAVES.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        let fault = std::env::var(FAULT_VARIABLE).ok().and_then(|v| {
            let (s, n) = v.split_once(':')?;
            (s.parse::<u64>().ok()? == save).then_some(Fault::Abort(n.parse().ok()?))
        });
        Self { fault, step: 0 }
    }

    /// Marks a step boundary; stops there when it is the one named.
    fn boundary(&mut self, what: &str) -> Result<()> {
        let step = self.step;
        self.step += 1;
        match self.fault {
            Some(Fault::Abort(n)) if n == step => {
                eprintln!("checkpoint fault injected before step {step} ({what})");
                std::process::abort();
            }
            Some(Fault::Fail(n)) if n == step => Err(Error::Checkpoint {
                path: PathBuf::from(what),
                message: format!("fault injected before step {step}"),
            }),
            _ => Ok(()),
        }
    }
}

/// fsyncs a file, or a directory (opened read-only) so its new entries and renames are
/// durable.
pub(crate) fn sync(path: &Path) -> Result<()> {
    std::fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

/// Creates (or truncates) the file `path` with `bytes`, fsynced.
pub(crate) fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).and_then(|()| f.sync_all()).map_err(io(path))
}

/// The file in a run directory holding the highest weight version ever published there.
pub const PUBLISHED: &str = "published.json";

/// Records that `version` was published from `run_dir`: written beside, fsynced, renamed
/// over. A learner that resumes from an older checkpoint numbers its next version above
/// this, so the versions actors see never go backwards (they ignore versions not newer
/// than the one they hold).
pub fn record_published(run_dir: &Path, version: u64) -> Result<()> {
    let path = run_dir.join(PUBLISHED);
    let tmp = run_dir.join(format!("{PUBLISHED}.tmp"));
    write_synced(&tmp, serde_json::json!({ "version": version }).to_string().as_bytes())?;
    std::fs::rename(&tmp, &path).map_err(io(&path))?;
    sync(run_dir)
}

/// The highest version published from `run_dir` (0 when none was); a damaged file is an
/// error naming it.
pub fn published_version(run_dir: &Path) -> Result<u64> {
    let path = run_dir.join(PUBLISHED);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(io(&path)(e)),
    };
    serde_json::from_str::<serde_json::Value>(&text)
        .ok()
        .and_then(|v| v.get("version").and_then(serde_json::Value::as_u64))
        .ok_or_else(|| Error::Checkpoint { path: path.clone(), message: "expected {\"version\": <integer>}".into() })
}

/// Writes every file of a checkpoint into `dir` (which must not exist), fsynced.
fn write_files(
    dir: &Path,
    vs: &VarStore,
    optimizer: &AdamW,
    state: &CheckpointState,
    extras: &[(&str, Vec<u8>)],
    faults: &mut Faults,
) -> Result<()> {
    faults.boundary("create the partial directory")?;
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    faults.boundary("write model.safetensors")?;
    let model = dir.join("model.safetensors");
    vs.save(&model)?;
    sync(&model)?;
    faults.boundary("write optimizer.safetensors")?;
    let moments = optimizer.state();
    let named: Vec<(&str, &Tensor)> = moments.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let opt = dir.join("optimizer.safetensors");
    Tensor::write_safetensors(&named, &opt)?;
    sync(&opt)?;
    faults.boundary("write state.json")?;
    let json = serde_json::to_vec_pretty(state)
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: e.to_string() })?;
    write_synced(&dir.join("state.json"), &json)?;
    for (name, bytes) in extras {
        faults.boundary(name)?;
        write_synced(&dir.join(name), bytes)?;
    }
    faults.boundary("fsync the partial directory")?;
    sync(dir)
}

/// Writes a standalone checkpoint directory `dir`: into `dir.partial` first, then renamed
/// into place (an existing `dir` is moved aside before and removed after).
pub fn save(
    dir: &Path,
    vs: &VarStore,
    optimizer: &AdamW,
    state: &CheckpointState,
    extras: &[(&str, Vec<u8>)],
) -> Result<()> {
    let tmp = dir.with_extension("partial");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    write_files(&tmp, vs, optimizer, state, extras, &mut Faults { fault: None, step: 0 })?;
    let old = dir.with_extension("replaced");
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        std::fs::rename(dir, &old).map_err(io(dir))?;
    }
    std::fs::rename(&tmp, dir).map_err(io(dir))?;
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        sync(parent)?;
    }
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(())
}

/// Saves the checkpoint of `step` in `run_dir` atomically (see the module docs), with the
/// stage files `extras` inside it, and points `checkpoints/latest` at it. With `keep`, only
/// that many newest checkpoints (at least 1) are kept afterwards, with the one
/// `checkpoints/best` records; older ones are removed last, once `latest` names the new one.
/// Returns the new checkpoint's directory.
pub fn save_in_run(
    run_dir: &Path,
    step: i64,
    vs: &VarStore,
    optimizer: &AdamW,
    state: &CheckpointState,
    extras: &[(&str, Vec<u8>)],
    keep: Option<usize>,
) -> Result<PathBuf> {
    save_with_faults(run_dir, step, vs, optimizer, state, extras, keep, Faults::from_env())
}

#[allow(clippy::too_many_arguments)]
fn save_with_faults(
    run_dir: &Path,
    step: i64,
    vs: &VarStore,
    optimizer: &AdamW,
    state: &CheckpointState,
    extras: &[(&str, Vec<u8>)],
    keep: Option<usize>,
    mut faults: Faults,
) -> Result<PathBuf> {
    let root = run_dir.join("checkpoints");
    std::fs::create_dir_all(&root).map_err(io(&root))?;
    let base = step_dir(run_dir, step);
    let name = |k: u32| -> PathBuf {
        if k == 0 {
            base.clone()
        } else {
            base.with_extension(k.to_string())
        }
    };
    let mut k = 0;
    while name(k).exists() {
        k += 1;
    }
    let dir = name(k);
    let tmp = dir.with_extension("partial");
    if tmp.exists() {
        // left by a crash: never named by `latest`
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    write_files(&tmp, vs, optimizer, state, extras, &mut faults)?;
    faults.boundary("rename the partial directory into place")?;
    std::fs::rename(&tmp, &dir).map_err(io(&dir))?;
    faults.boundary("fsync checkpoints/")?;
    sync(&root)?;
    let file_name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    faults.boundary("write checkpoints/latest.tmp")?;
    let pointer_tmp = root.join(format!("{LATEST}.tmp"));
    write_synced(&pointer_tmp, format!("{file_name}\n").as_bytes())?;
    faults.boundary("rename checkpoints/latest.tmp over checkpoints/latest")?;
    let pointer = root.join(LATEST);
    if pointer.is_dir() {
        // a checkpoint directory of the layout before the pointer file: move it aside (a
        // crash before the next rename leaves `latest.tmp`, which readers fall back to)
        let legacy = root.join("latest.legacy");
        std::fs::rename(&pointer, &legacy).map_err(io(&pointer))?;
        faults.boundary("rename the legacy latest directory aside")?;
    }
    std::fs::rename(&pointer_tmp, &pointer).map_err(io(&pointer))?;
    faults.boundary("fsync checkpoints/ after the pointer")?;
    sync(&root)?;
    if let Some(keep) = keep {
        faults.boundary("remove older checkpoints")?;
        // the new checkpoint is complete and named by `latest`: a checkpoint that cannot be
        // removed now costs disk, not the save
        if let Err(e) = prune(&root, &file_name, keep.max(1)) {
            tracing::warn!(error = %e, "older checkpoints not removed");
        }
    }
    Ok(dir)
}

/// Suffix a pruned checkpoint's directory is renamed to before it is removed.
const PRUNED: &str = "pruned";

/// Removes all but the `keep` newest complete checkpoints of `root` (`checkpoints/`), never
/// the one `latest` names nor the one `checkpoints/best` records (a `*.partial` directory is
/// not a complete checkpoint: never listed, never removed). Each goes by a rename to
/// `*.pruned` first; what a crash left of such a directory is removed here. With a record of
/// the best that cannot be read, nothing is removed (it may protect any of them).
fn prune(root: &Path, latest: &str, keep: usize) -> Result<()> {
    let best = match read_best_in(root) {
        Ok(best) => best.map(|b| b.checkpoint),
        Err(e) => {
            tracing::warn!(error = %e, "older checkpoints kept: the record of the best one cannot be read");
            return Ok(());
        }
    };
    for entry in std::fs::read_dir(root).map_err(io(root))?.filter_map(|e| e.ok()) {
        let name = entry.file_name().to_string_lossy().to_string();
        if name.starts_with("step-") && name.ends_with(&format!(".{PRUNED}")) && entry.path().is_dir() {
            std::fs::remove_dir_all(entry.path()).map_err(io(&entry.path()))?;
        }
    }
    let dirs = step_dirs(root)?;
    let excess = dirs.len().saturating_sub(keep);
    for (_, _, path) in dirs.into_iter().take(excess) {
        let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        if name == latest || best.as_deref() == Some(name.as_str()) {
            continue;
        }
        let doomed = root.join(format!("{name}.{PRUNED}"));
        std::fs::rename(&path, &doomed).map_err(io(&path))?;
        std::fs::remove_dir_all(&doomed).map_err(io(&doomed))?;
    }
    Ok(())
}

/// The record of the best checkpoint of a run directory (`checkpoints/best`), `None` when
/// no evaluated checkpoint was recorded; a damaged file is an error naming it.
pub fn read_best(run_dir: &Path) -> Result<Option<BestCheckpoint>> {
    read_best_in(&run_dir.join("checkpoints"))
}

fn read_best_in(root: &Path) -> Result<Option<BestCheckpoint>> {
    let path = root.join(BEST);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map(Some).map_err(|e| Error::Checkpoint {
            message: format!(
                "expected {{\"checkpoint\": <name>, \"step\": .., \"split\": .., \"episodes\": .., \"sr\": ..}}: {e}"
            ),
            path,
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&path)(e)),
    }
}

/// Records the evaluation of `checkpoint` (a checkpoint directory of `run_dir`, of `step`):
/// `summaries` per split, of which the first of [`SELECTION_SPLITS`] present counts. It
/// becomes `checkpoints/best` when none is recorded yet, when the recorded one no longer
/// exists, or when its success rate is higher (a tie keeps the earlier one); the file is
/// written beside, fsynced and renamed over. Returns the record when it became the best,
/// `None` when it did not or when no selection split was evaluated.
pub fn record_evaluation(
    run_dir: &Path,
    checkpoint: &Path,
    step: i64,
    summaries: &[(String, Summary)],
) -> Result<Option<BestCheckpoint>> {
    let Some((split, summary)) = SELECTION_SPLITS
        .iter()
        .find_map(|want| summaries.iter().find(|(split, s)| split == want && s.episodes > 0 && s.sr.is_finite()))
    else {
        return Ok(None);
    };
    let root = run_dir.join("checkpoints");
    let name = checkpoint.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    if name.is_empty() || !root.join(&name).is_dir() {
        return Err(Error::Checkpoint {
            path: checkpoint.to_path_buf(),
            message: format!("not a checkpoint of {}", run_dir.display()),
        });
    }
    let current = read_best_in(&root).unwrap_or_else(|e| {
        tracing::warn!(error = %e, "the record of the best checkpoint cannot be read: replaced");
        None
    });
    if let Some(best) = current.filter(|b| root.join(&b.checkpoint).is_dir()) {
        if best.checkpoint == name || summary.sr <= best.sr {
            return Ok(None);
        }
    }
    let best =
        BestCheckpoint { checkpoint: name, step, split: split.clone(), episodes: summary.episodes, sr: summary.sr };
    let bytes = serde_json::to_vec_pretty(&best)
        .map_err(|e| Error::Checkpoint { path: root.join(BEST), message: e.to_string() })?;
    let tmp = root.join(format!("{BEST}.tmp"));
    write_synced(&tmp, &bytes)?;
    let path = root.join(BEST);
    std::fs::rename(&tmp, &path).map_err(io(&path))?;
    sync(&root)?;
    Ok(Some(best))
}

/// The checkpoint `checkpoints/latest` names in a run directory, if any. Where a crash
/// left no pointer: the fsynced `latest.tmp` it was about to become, else the newest
/// `step-*` directory (every one is complete: it is renamed from `*.partial` only after
/// all its files are fsynced), else a checkpoint directory of the layout before the
/// pointer file (`latest` or `latest.legacy` as a directory).
pub fn latest_checkpoint(run_dir: &Path) -> Option<PathBuf> {
    let root = run_dir.join("checkpoints");
    let pointer = root.join(LATEST);
    if pointer.is_dir() {
        return Some(pointer);
    }
    for file in [pointer, root.join(format!("{LATEST}.tmp"))] {
        if let Ok(name) = std::fs::read_to_string(&file) {
            if !name.trim().is_empty() {
                return Some(root.join(name.trim()));
            }
        }
    }
    if let Some(newest) = step_dirs(&root).ok().and_then(|d| d.into_iter().last()) {
        return Some(newest.2);
    }
    let legacy = root.join("latest.legacy");
    legacy.is_dir().then_some(legacy)
}

/// Complete checkpoint directories of `root` (`step-N` and `step-N.k`), oldest first.
fn step_dirs(root: &Path) -> Result<Vec<(i64, u32, PathBuf)>> {
    let mut dirs: Vec<(i64, u32, PathBuf)> = std::fs::read_dir(root)
        .map_err(io(root))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let rest = name.strip_prefix("step-")?;
            let (step, k) = match rest.split_once('.') {
                Some((s, k)) => (s.parse().ok()?, k.parse().ok()?),
                None => (rest.parse().ok()?, 0),
            };
            e.path().is_dir().then(|| (step, k, e.path()))
        })
        .collect();
    dirs.sort();
    Ok(dirs)
}

/// A checkpoint's `state.json`, and for layout 2 the pre-training state it also held.
fn read_state_file(dir: &Path) -> Result<(CheckpointState, Option<PretrainState>)> {
    let path = dir.join("state.json");
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    let bad = |e: serde_json::Error| Error::Checkpoint { path: dir.to_path_buf(), message: format!("state.json: {e}") };
    #[derive(Deserialize)]
    struct Version {
        version: u32,
    }
    match serde_json::from_slice::<Version>(&bytes).map_err(bad)?.version {
        CHECKPOINT_VERSION => Ok((validated(dir, serde_json::from_slice(&bytes).map_err(bad)?)?, None)),
        2 => {
            let (state, pretrain) = serde_json::from_slice::<StateV2>(&bytes).map_err(bad)?.split();
            Ok((validated(dir, state)?, Some(pretrain)))
        }
        version => Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            message: format!(
                "state.json: layout version {version} (expected {CHECKPOINT_VERSION} or 2; version 1 conditioned on \
                 reward-decremented returns that leak the goal at test time: retrain)"
            ),
        }),
    }
}

/// Reads `state.json` of a checkpoint (layout 3, or 2 converted).
pub fn read_state(dir: &Path) -> Result<CheckpointState> {
    read_state_file(dir).map(|(state, _)| state)
}

/// Refuses a state whose policy shape cannot be built (a hand-edited or damaged file),
/// naming the checkpoint.
fn validated(dir: &Path, state: CheckpointState) -> Result<CheckpointState> {
    state
        .policy
        .validate()
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("state.json: policy: {e}") })?;
    Ok(state)
}

/// Reads the pre-training state of a checkpoint: its `pretrain.json` (layout 2: from
/// `state.json`). `None` when the checkpoint has none (one written without pre-training).
pub fn read_pretrain_state(dir: &Path) -> Result<Option<PretrainState>> {
    match read_pretrain_file(dir)? {
        Some(file) => Ok(Some(file)),
        None => Ok(read_state_file(dir)?.1),
    }
}

/// [`read_state`] and [`read_pretrain_state`] together, reading `state.json` once.
pub fn read_states(dir: &Path) -> Result<(CheckpointState, Option<PretrainState>)> {
    let (state, embedded) = read_state_file(dir)?;
    Ok((state, read_pretrain_file(dir)?.or(embedded)))
}

/// `pretrain.json`, `None` when the checkpoint has no such file.
fn read_pretrain_file(dir: &Path) -> Result<Option<PretrainState>> {
    let path = dir.join(PRETRAIN_STATE);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("{PRETRAIN_STATE}: {e}") }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::Io { path, source: e }),
    }
}

/// Loads model weights into `vs` (whose variables must match).
pub fn load_model(dir: &Path, vs: &mut VarStore) -> Result<()> {
    let path = dir.join("model.safetensors");
    vs.load(&path)
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("model.safetensors: {e}") })
}

/// Loads optimizer moments.
pub fn load_optimizer(dir: &Path, optimizer: &mut AdamW) -> Result<()> {
    let path = dir.join("optimizer.safetensors");
    let tensors: BTreeMap<String, Tensor> = Tensor::read_safetensors(&path)
        .map_err(|e| Error::Checkpoint { path: dir.to_path_buf(), message: format!("optimizer.safetensors: {e}") })?
        .into_iter()
        .collect();
    let missing = optimizer.load_state(&tensors);
    if !missing.is_empty() {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            message: format!("optimizer state lacks {} parameter(s), e.g. {}", missing.len(), missing[0]),
        });
    }
    Ok(())
}

/// Refuses to resume on different data, features or encoder.
pub fn check_identity(dir: &Path, saved: &RunIdentity, current: &RunIdentity) -> Result<()> {
    let mut diffs = Vec::new();
    if saved.data != current.data {
        diffs.push(format!("data: checkpoint '{}', now '{}'", saved.data, current.data));
    }
    if !crate::identity::features_match(&saved.features, &current.features) {
        diffs.push(format!("features: checkpoint '{}', now '{}'", saved.features, current.features));
    }
    if saved.encoder != current.encoder {
        diffs.push(format!("encoder: checkpoint '{}', now '{}'", saved.encoder, current.encoder));
    }
    if diffs.is_empty() {
        Ok(())
    } else {
        Err(Error::Checkpoint { path: dir.to_path_buf(), message: format!("cannot resume: {}", diffs.join("; ")) })
    }
}

/// The checkpoint directory for `step` under a run directory.
pub fn step_dir(run_dir: &Path, step: i64) -> PathBuf {
    run_dir.join("checkpoints").join(format!("step-{step:07}"))
}

/// Loads a checkpoint's policy for inference: its state and the model (frozen) on `device`.
pub fn load_policy(
    dir: &Path,
    device: tch::Device,
) -> Result<(CheckpointState, VarStore, vlngpt_policy::model::VlnGpt)> {
    let state = read_state(dir)?;
    let mut vs = VarStore::new(device);
    let model = vlngpt_policy::model::VlnGpt::new(&vs.root(), &state.policy);
    load_model(dir, &mut vs)?;
    vs.freeze();
    Ok((state, vs, model))
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use tch::nn::VarStore;
    use vlngpt_policy::config::{PolicyConfig, Preset};

    use super::*;
    use crate::pretrain_config::PretrainConfig;

    fn state(step: i64) -> CheckpointState {
        CheckpointState {
            version: CHECKPOINT_VERSION,
            step,
            policy: PolicyConfig::preset(Preset::Tiny, 8, 8),
            sim: SimConfig { max_steps: 9, ..SimConfig::default() },
            identity: RunIdentity { data: "d".into(), features: "f".into(), encoder: "e".into() },
            target_return: 1.0,
        }
    }

    fn store() -> (VarStore, AdamW) {
        let vs = VarStore::new(tch::Device::Cpu);
        let _w = vs.root().var("w", &[3, 2], tch::nn::Init::Const(0.5));
        let opt = AdamW::new(&vs, 0.0);
        (vs, opt)
    }

    /// Whether `latest` names a complete checkpoint: its state, model, optimizer and stage
    /// file all load; returns its step.
    fn loadable_step(run: &Path) -> i64 {
        let dir = latest_checkpoint(run).expect("latest names a checkpoint");
        let s = read_state(&dir).expect("state.json loads");
        let (mut vs, mut opt) = store();
        load_model(&dir, &mut vs).expect("model loads");
        load_optimizer(&dir, &mut opt).expect("optimizer loads");
        let stage = std::fs::read(dir.join("stage.json")).expect("stage file inside the checkpoint");
        assert_eq!(stage, format!("{{\"step\":{}}}", s.step).into_bytes(), "stage file of the same save");
        s.step
    }

    fn save(run: &Path, step: i64, fault: Option<u64>) -> Result<PathBuf> {
        let (vs, opt) = store();
        let extras = [("stage.json", format!("{{\"step\":{step}}}").into_bytes())];
        let faults = Faults { fault: fault.map(Fault::Fail), step: 0 };
        save_with_faults(run, step, &vs, &opt, &state(step), &extras, Some(2), faults)
    }

    #[test]
    fn a_save_stopped_at_any_step_leaves_the_previous_or_the_new_checkpoint() {
        let mut boundaries = 0;
        for at in 0.. {
            let tmp = tempfile::tempdir().expect("tempdir");
            let run = tmp.path();
            save(run, 10, None).expect("first save");
            save(run, 20, None).expect("second save");
            match save(run, 30, Some(at)) {
                Ok(_) => {
                    // past the last boundary: the save completed
                    assert_eq!(loadable_step(run), 30);
                    break;
                }
                Err(e) => assert!(e.to_string().contains("fault injected"), "{e}"),
            }
            boundaries += 1;
            let step = loadable_step(run);
            assert!(step == 20 || step == 30, "stopped before step {at}: latest is step {step}");
            // the run goes on: the next save succeeds over whatever the stop left behind
            save(run, 40, None).expect("save after a stopped one");
            assert_eq!(loadable_step(run), 40);
            let kept = std::fs::read_dir(run.join("checkpoints"))
                .expect("dir")
                .filter(|e| {
                    e.as_ref()
                        .is_ok_and(|e| e.path().is_dir() && !e.file_name().to_string_lossy().ends_with(".partial"))
                })
                .count();
            assert!(kept <= 3, "older checkpoints are pruned ({kept} left)");
        }
        assert!(boundaries >= 10, "every step of a save was tried ({boundaries})");
    }

    /// The directories of `checkpoints/`, by name.
    fn dirs(run: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
            .expect("dir")
            .filter_map(|e| e.ok())
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().to_string_lossy().to_string())
            .collect();
        names.sort();
        names
    }

    fn evaluated(split: &str, sr: f64) -> (String, Summary) {
        (split.to_string(), Summary { episodes: 10, sr, ..Summary::default() })
    }

    #[test]
    fn pruning_keeps_the_newest_k_the_best_and_latest() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let run = tmp.path();
        let (vs, opt) = store();
        let save = |step: i64, keep: usize| {
            let faults = Faults { fault: None, step: 0 };
            save_with_faults(run, step, &vs, &opt, &state(step), &[], Some(keep), faults).expect("save")
        };
        let names = |steps: &[i64]| steps.iter().map(|s| format!("step-{s:07}")).collect::<Vec<_>>();
        for step in 1..=3 {
            save(step, 3);
        }
        // step 2 evaluates best; at step 3 val_unseen counts, not val_seen
        let best = record_evaluation(run, &step_dir(run, 2), 2, &[evaluated("val_unseen", 40.0)]).expect("records");
        assert_eq!(best.map(|b| (b.checkpoint, b.step)), Some(("step-0000002".to_string(), 2)));
        let worse = [evaluated("val_seen", 90.0), evaluated("val_unseen", 30.0)];
        assert_eq!(record_evaluation(run, &step_dir(run, 3), 3, &worse).expect("records"), None);
        let tie = [evaluated("val_unseen", 40.0)];
        assert_eq!(
            record_evaluation(run, &step_dir(run, 3), 3, &tie).expect("records"),
            None,
            "a tie keeps the earlier"
        );
        assert_eq!(read_best(run).expect("reads").map(|b| b.sr), Some(40.0));
        // the old best stays however many newer ones come
        for step in 4..=9 {
            save(step, 3);
        }
        assert_eq!(dirs(run), names(&[2, 7, 8, 9]));
        assert_eq!(loadable_step_of(run), 9);
        // a better one takes its place, and the old best goes at the next save
        let better = record_evaluation(run, &step_dir(run, 9), 9, &[evaluated("val_unseen", 50.0)]).expect("records");
        assert_eq!(better.map(|b| b.checkpoint), Some("step-0000009".to_string()));
        save(10, 3);
        assert_eq!(dirs(run), names(&[8, 9, 10]));
        // K = 1: the newest (latest) and the best
        save(11, 1);
        assert_eq!(dirs(run), names(&[9, 11]));
        // what a crash left of a pruned directory goes; a checkpoint being written stays
        std::fs::create_dir_all(run.join("checkpoints/step-0000005.pruned")).expect("mkdir");
        std::fs::create_dir_all(run.join("checkpoints/step-0000012.partial")).expect("mkdir");
        save(13, 1);
        assert_eq!(dirs(run), vec!["step-0000009".to_string(), "step-0000012.partial".into(), "step-0000013".into()]);
        // the checkpoint `latest` names is kept even where it is not among the newest
        for step in 20..=22 {
            save(step, 5);
        }
        prune(&run.join("checkpoints"), "step-0000020", 1).expect("prunes");
        assert_eq!(
            dirs(run),
            vec![
                "step-0000009".to_string(),
                "step-0000012.partial".into(),
                "step-0000020".into(),
                "step-0000022".into()
            ]
        );
        // an unreadable record of the best protects every checkpoint; a new evaluation replaces it
        std::fs::write(run.join("checkpoints").join(BEST), "{").expect("write");
        assert!(read_best(run).expect_err("damaged").to_string().contains("best"));
        save(23, 1);
        assert_eq!(dirs(run).len(), 5);
        assert!(record_evaluation(run, &step_dir(run, 23), 23, &[evaluated("val_seen", 1.0)])
            .expect("records")
            .is_some());
        save(24, 1);
        assert_eq!(dirs(run), vec!["step-0000012.partial".to_string(), "step-0000023".into(), "step-0000024".into()]);
        // an evaluation of a directory that is not a checkpoint of the run is refused; none of a
        // selection split records nothing
        let elsewhere = tmp.path().join("elsewhere");
        assert!(record_evaluation(run, &elsewhere, 1, &[evaluated("val_seen", 99.0)]).is_err());
        assert_eq!(record_evaluation(run, &step_dir(run, 24), 24, &[evaluated("train", 99.0)]).expect("ok"), None);
    }

    /// The step of the checkpoint `latest` names (its state alone).
    fn loadable_step_of(run: &Path) -> i64 {
        read_state(&latest_checkpoint(run).expect("latest")).expect("state").step
    }

    #[test]
    fn a_legacy_latest_directory_is_still_found_and_replaced_by_a_pointer() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let run = tmp.path();
        let (vs, opt) = store();
        save_standalone(&run.join("checkpoints").join(LATEST), &vs, &opt);
        assert_eq!(latest_checkpoint(run), Some(run.join("checkpoints").join(LATEST)));
        save(run, 5, None).expect("save");
        assert!(run.join("checkpoints").join(LATEST).is_file());
        assert_eq!(loadable_step(run), 5);
    }

    #[test]
    fn a_stopped_first_save_or_a_stopped_save_over_a_legacy_layout_never_leaves_a_broken_latest() {
        for legacy in [false, true] {
            for at in 0..20 {
                let tmp = tempfile::tempdir().expect("tempdir");
                let run = tmp.path();
                if legacy {
                    let (vs, opt) = store();
                    save_standalone(&run.join("checkpoints").join(LATEST), &vs, &opt);
                }
                let done = save(run, 7, Some(at)).is_ok();
                match latest_checkpoint(run) {
                    Some(dir) => {
                        let s = read_state(&dir).unwrap_or_else(|e| panic!("legacy={legacy} at={at}: {e}"));
                        assert!(s.step == 1 || s.step == 7, "legacy={legacy} at={at}: step {}", s.step);
                    }
                    None => assert!(!legacy && !done, "legacy={legacy} at={at}: no checkpoint found"),
                }
                if done {
                    break;
                }
            }
        }
    }

    fn save_standalone(dir: &Path, vs: &VarStore, opt: &AdamW) {
        super::save(dir, vs, opt, &state(1), &[]).expect("standalone save");
    }

    /// Layout-2 `state.json` files as earlier versions wrote them: a real one (pre-training
    /// on the embedded default, 800 steps) and one without the keys that had defaults.
    const V2_FIXTURES: [(&str, &str); 2] = [
        ("state-v2.json", include_str!("../tests/fixtures/state-v2.json")),
        ("state-v2-minimal.json", include_str!("../tests/fixtures/state-v2-minimal.json")),
    ];

    #[test]
    fn layout_2_files_as_written_are_read() {
        for (name, text) in V2_FIXTURES {
            let tmp = tempfile::tempdir().expect("tempdir");
            std::fs::write(tmp.path().join("state.json"), text).expect("write");
            let state = read_state(tmp.path()).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!((state.version, state.step, state.target_return), (CHECKPOINT_VERSION, 800, 1.0), "{name}");
            assert_eq!(state.sim, SimConfig::default(), "{name}");
            assert_eq!(state.policy.n_embd, 256, "{name}");
            assert_eq!(state.identity.encoder, "minilm-384", "{name}");
            let pre = read_pretrain_state(tmp.path()).expect("reads").expect("layout 2 holds the pre-training state");
            let expected = PretrainConfig { seed: 0, ..PretrainConfig::for_preset(Preset::Small).with_iterations(800) };
            assert_eq!(pre.config, expected, "{name}");
            // the generator's 128-bit state does not fit a JSON value: compared as text
            let rng = serde_json::to_string(&pre.rng).expect("json");
            let compact: String = text.chars().filter(|c| !c.is_whitespace()).collect();
            assert!(compact.contains(&format!("\"rng\":{rng}")), "{name}: the generator is the file's ({rng})");
        }
    }

    #[test]
    fn a_layout_2_state_is_read_as_state_and_pretraining_state() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        let mut train = serde_json::to_value(PretrainConfig::for_preset(Preset::Tiny)).expect("json");
        train["sim"] = serde_json::to_value(SimConfig { max_steps: 11, ..SimConfig::default() }).expect("json");
        let v2 = serde_json::json!({
            "version": 2,
            "step": 42,
            "policy": PolicyConfig::preset(Preset::Tiny, 8, 8),
            "train": train,
            "identity": { "data": "d", "features": "f", "encoder": "e" },
            "rng": "RNG",
            "target_return": 0.75,
        });
        // the generator's 128-bit state does not fit a JSON value: spliced in as text
        let rng = serde_json::to_string(&Pcg64Mcg::seed_from_u64(5)).expect("json");
        let v2_text = |v: &serde_json::Value| v.to_string().replace("\"RNG\"", &rng);
        std::fs::write(dir.join("state.json"), v2_text(&v2)).expect("write");
        let read = read_state(dir).expect("layout 2 reads");
        assert_eq!((read.step, read.sim.max_steps, read.target_return), (42, 11, 0.75));
        let pre = read_pretrain_state(dir).expect("reads").expect("layout 2 holds the pre-training state");
        assert_eq!(pre.config, PretrainConfig::for_preset(Preset::Tiny));
        assert_eq!(pre.rng, Pcg64Mcg::seed_from_u64(5));

        // layout 3: the pre-training state is its own file, and a checkpoint without one has none
        let (vs, opt) = store();
        let stage =
            PretrainState { config: PretrainConfig::for_preset(Preset::Small), rng: Pcg64Mcg::seed_from_u64(6) };
        let with = dir.join("with");
        super::save(&with, &vs, &opt, &state(3), &[stage.to_stage_file().expect("bytes")]).expect("save");
        let read = read_pretrain_state(&with).expect("reads").expect("pretrain.json");
        assert_eq!((read.config, read.rng), (stage.config, stage.rng));
        assert_eq!(read_state(&with).expect("state").sim.max_steps, 9);
        let without = dir.join("without");
        super::save(&without, &vs, &opt, &state(3), &[]).expect("save");
        assert!(read_pretrain_state(&without).expect("reads").is_none());

        // a version it does not know is refused, naming the file and the version
        let mut v1 = v2.clone();
        v1["version"] = 1.into();
        std::fs::write(dir.join("state.json"), v2_text(&v1)).expect("write");
        let e = read_state(dir).expect_err("layout 1 is refused").to_string();
        assert!(e.contains("state.json") && e.contains("layout version 1"), "{e}");
    }
}
