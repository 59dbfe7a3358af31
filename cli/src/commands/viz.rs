//! `vlngpt viz`: episodes drawn on the floor plan of their scan (PNG and SVG), from a
//! predictions file or from replay, with the expert's path or another run's predictions
//! beside the agent's.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::Args;
use vlngpt_common::dataset::{DataSource, NavData};
use vlngpt_common::floorplan::{draw_episode, EpisodePicture};
use vlngpt_common::graph::NodeId;
use vlngpt_common::metrics::SUCCESS_RADIUS;
use vlngpt_common::predictions::read_predictions;
use vlngpt_common::r2r::NavEpisode;
use vlngpt_replay::inspect::Filter;

use super::security::SecurityArgs;

/// Arguments of `vlngpt viz`.
#[derive(Debug, Args)]
pub struct VizArgs {
    /// Data directory in R2R's layout; without it the embedded environment is used.
    #[arg(long, env = "VLNGPT_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Seed of the embedded environment.
    #[arg(long, default_value_t = vlngpt_common::embedded::EmbeddedConfig::default().seed)]
    pub env_seed: u64,
    /// The agent's paths: an official-format predictions file (`eval` writes them).
    #[arg(long, conflicts_with_all = ["replay_dir", "replay_endpoint"])]
    pub preds: Option<PathBuf>,
    /// The agent's paths: trajectories in a replay shard's segment directory.
    #[arg(long, conflicts_with = "replay_endpoint")]
    pub replay_dir: Option<PathBuf>,
    /// The agent's paths: trajectories of a live replay shard (`host:port`).
    #[arg(long)]
    pub replay_endpoint: Option<String>,
    /// With a replay source, also draw the expert demonstrations seeded into replay.
    #[arg(long)]
    pub include_demos: bool,
    /// Draw this run's predictions in blue instead of the expert path.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// Episodes to draw (repeatable); default: the first `--count` that can be drawn.
    #[arg(long = "instr-id")]
    pub instr_ids: Vec<String>,
    /// How many episodes when no --instr-id is given.
    #[arg(long, default_value_t = 4)]
    pub count: usize,
    /// Output directory (`<instr_id>.png` and `.svg`).
    #[arg(long, default_value = "viz")]
    pub out: PathBuf,
    /// TLS and token of the live shard.
    #[command(flatten)]
    pub security: SecurityArgs,
}

/// One agent path to draw.
struct AgentPath {
    instr_id: String,
    viewpoints: Vec<String>,
    success: Option<bool>,
    label: String,
}

fn dedup(viewpoints: impl IntoIterator<Item = String>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for v in viewpoints {
        if out.last() != Some(&v) {
            out.push(v);
        }
    }
    out
}

fn from_predictions(path: &std::path::Path) -> anyhow::Result<Vec<AgentPath>> {
    Ok(read_predictions(path)?
        .into_iter()
        .map(|p| AgentPath {
            instr_id: p.instr_id,
            viewpoints: dedup(p.trajectory.into_iter().map(|(v, _, _)| v)),
            success: None,
            label: format!("predictions {}", path.display()),
        })
        .collect())
}

fn from_replay(args: &VizArgs) -> anyhow::Result<Vec<AgentPath>> {
    let filter = Filter { offline: (!args.include_demos).then_some(false), ..Filter::default() };
    let entries = super::replay_inspect::load_entries(
        args.replay_dir.as_deref(),
        args.replay_endpoint.as_slice(),
        &args.security,
        Duration::from_secs(60),
        &filter,
    )?;
    Ok(entries
        .into_iter()
        .map(|e| {
            let r = e.record;
            let mut vps: Vec<String> = r.steps.iter().map(|s| s.viewpoint.clone()).collect();
            // the last decision may have moved the agent
            if let Some(last) = r.steps.last() {
                if last.action > 0 {
                    if let Some(c) = last.candidates.get(last.action as usize - 1) {
                        vps.push(c.clone());
                    }
                }
            }
            AgentPath {
                instr_id: r.instr_id.clone(),
                viewpoints: dedup(vps),
                success: Some(r.outcome.success),
                label: format!("replay {}:{} (policy version {})", r.actor_id, r.sequence, r.policy_version),
            }
        })
        .collect())
}

/// Runs `vlngpt viz`.
pub fn run(args: &VizArgs) -> anyhow::Result<ExitCode> {
    let data = NavData::load(&DataSource::from_args(args.data_dir.as_deref(), args.env_seed))
        .context("loading the navigation data")?;
    let mut episodes: HashMap<String, Arc<NavEpisode>> = HashMap::new();
    for split in data.split_names() {
        for e in data.episodes(&split)? {
            episodes.insert(e.episode.instr_id.clone(), e);
        }
    }
    let agents = match (&args.preds, args.replay_dir.is_some() || args.replay_endpoint.is_some()) {
        (Some(p), _) => from_predictions(p)?,
        (None, true) => from_replay(args)?,
        (None, false) => bail!("say where the agent's paths come from: --preds, --replay-dir or --replay-endpoint"),
    };
    let compare: HashMap<String, Vec<String>> = match &args.compare {
        Some(p) => from_predictions(p)?.into_iter().map(|a| (a.instr_id, a.viewpoints)).collect(),
        None => HashMap::new(),
    };
    let wanted: Vec<&AgentPath> = if args.instr_ids.is_empty() {
        agents.iter().filter(|a| episodes.contains_key(&a.instr_id)).take(args.count).collect()
    } else {
        let mut out = Vec::new();
        for id in &args.instr_ids {
            match agents.iter().find(|a| &a.instr_id == id) {
                Some(a) => out.push(a),
                None => bail!("no path for instr_id '{id}' in the agent's source"),
            }
        }
        out
    };
    if wanted.is_empty() {
        bail!("none of the agent's paths belongs to an episode of {}", data.name);
    }
    for a in wanted {
        let Some(ep) = episodes.get(&a.instr_id) else {
            bail!("instr_id '{}' is not an episode of {}", a.instr_id, data.name);
        };
        let scene = &ep.scene;
        let agent: Vec<NodeId> = scene
            .nodes(&a.viewpoints)
            .with_context(|| format!("{}: the agent's path is not in scan {}", a.instr_id, scene.scan()))?;
        if agent.is_empty() {
            bail!("{}: the agent's path is empty", a.instr_id);
        }
        let other = match compare.get(&a.instr_id) {
            Some(vps) => Some((
                "compared run".to_string(),
                scene.nodes(vps).with_context(|| format!("{}: the compared path is not in the scan", a.instr_id))?,
            )),
            None if args.compare.is_some() => None,
            None => Some(("expert".to_string(), ep.path.clone())),
        };
        let goal = ep.goal();
        let nav_error = goal.map(|g| scene.paths.distance(*agent.last().expect("non-empty"), g));
        let success = a.success.or(nav_error.map(|d| d < SUCCESS_RADIUS));
        let caption = format!(
            "{} · scan {} · {}{}",
            a.instr_id,
            scene.scan(),
            a.label,
            nav_error.map_or(String::new(), |d| format!(" · navigation error {d:.1} m"))
        );
        let pic = EpisodePicture { scene, instruction: ep.episode.instruction.clone(), caption, agent, other, success };
        for ext in ["png", "svg"] {
            let path = args.out.join(format!("{}.{ext}", a.instr_id));
            draw_episode(&path, &pic)?;
            println!("{}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
