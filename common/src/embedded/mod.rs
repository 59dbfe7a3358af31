//! The embedded environment: procedurally generated houses that make a real
//! language-grounded navigation task without any downloaded data. It is the default data
//! source when no data directory is given, and `vlngpt data gen-embedded` writes it in
//! R2R's own file layout so everything that reads R2R reads it.
//!
//! - [`layout`]: rooms of named types, doors, viewpoints and objects;
//! - [`vision`]: per-view features from a fixed seeded codebook;
//! - [`instructions`]: instructions generated from each path.
//!
//! Splits: `train` and `val_seen` share houses (val_seen reuses train start viewpoints
//! with new goals), `val_unseen` houses never appear in train.

pub mod instructions;
pub mod layout;
pub mod vision;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::connectivity::{connectivity_path, write_records, write_scan_list, ConnectivityRecord};
use crate::error::{write_file, Error, Result};
use crate::features::FeatureStore;
use crate::graph::{NavGraph, NodeId};
use crate::r2r::{task_path, write_task_file, R2rPath};
use crate::scene::{Scene, World};
use layout::{House, Place};
use vision::Codebook;

/// Name of the feature file inside a data directory written by this project.
pub const FEATURE_FILE: &str = "features/views.safetensors";

/// Parameters of the embedded environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EmbeddedConfig {
    /// Master seed.
    pub seed: u64,
    /// Houses used by train and val_seen.
    pub train_houses: usize,
    /// Houses used only by val_unseen.
    pub unseen_houses: usize,
    /// Width D of the view features.
    pub feature_dim: usize,
    /// Standard deviation of the feature noise.
    pub noise: f64,
    /// Start viewpoints per train house.
    pub train_starts_per_house: usize,
    /// Goals per start viewpoint (train and val_unseen).
    pub goals_per_start: usize,
    /// val_seen paths per train house.
    pub val_seen_paths_per_house: usize,
    /// val_unseen paths per unseen house.
    pub val_unseen_paths_per_house: usize,
    /// Instructions per path.
    pub instructions_per_path: usize,
    /// Instructions kept per train path (a cap: all `instructions_per_path` are generated
    /// and the rest dropped, so val_seen and val_unseen are the same whatever it is).
    /// Fewer instructions cost less text-encoder time.
    pub train_instructions_per_path: usize,
}

impl Default for EmbeddedConfig {
    fn default() -> Self {
        Self {
            seed: 7,
            // the policy overfits the houses it trains on: with 24 SAP accuracy was 83 % on
            // train vs 71 % on val_unseen after 400 steps; going from 72 to 216 houses took
            // val_unseen SR from 50.5 to 63.1 at the same budget (docs/results.md)
            train_houses: 216,
            unseen_houses: 6,
            feature_dim: 128,
            noise: 0.1,
            train_starts_per_house: 12,
            goals_per_start: 4,
            // one per house: 648 val_seen episodes, as many as val_unseen
            val_seen_paths_per_house: 1,
            val_unseen_paths_per_house: 40,
            instructions_per_path: 3,
            train_instructions_per_path: 3,
        }
    }
}

/// Path shape constraints, as in R2R.
const MIN_VIEWPOINTS: usize = 4;
const MAX_VIEWPOINTS: usize = 7;
const MIN_LENGTH: f64 = 5.0;
const MAX_LENGTH: f64 = 20.0;

/// A generated embedded environment.
#[derive(Debug, Clone)]
pub struct EmbeddedEnv {
    /// The parameters it was generated with.
    pub config: EmbeddedConfig,
    /// The houses, train houses first.
    pub houses: Vec<House>,
    /// Paths per split.
    pub splits: BTreeMap<String, Vec<R2rPath>>,
    /// View features of every viewpoint.
    pub features: FeatureStore,
}

/// Stream index of unseen house 0: unseen houses draw from streams of their own, so
/// val_unseen is the same whatever the number of train houses.
const UNSEEN_STREAMS: usize = 1 << 16;

/// First path id of val_unseen.
const UNSEEN_PATH_IDS: u64 = 1_000_000;

/// The random stream of house `i` (train houses first, then unseen ones).
fn house_stream(config: &EmbeddedConfig, i: usize) -> usize {
    if i < config.train_houses {
        i
    } else {
        UNSEEN_STREAMS + (i - config.train_houses)
    }
}

/// What the scan id of every house of the environment generated with `seed` starts with.
pub fn scan_prefix(seed: u64) -> String {
    format!("emb{seed:x}")
}

/// The scan id of house `i`.
fn house_scan(config: &EmbeddedConfig, i: usize) -> String {
    let prefix = scan_prefix(config.seed);
    if i < config.train_houses {
        format!("{prefix}h{i:03}")
    } else {
        format!("{prefix}u{:03}", i - config.train_houses)
    }
}

fn stream(seed: u64, house: usize, purpose: u64) -> Pcg64Mcg {
    Pcg64Mcg::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((house as u64) << 8) ^ purpose)
}

impl EmbeddedEnv {
    /// Generates the environment (deterministic in `config`).
    pub fn generate(config: &EmbeddedConfig) -> Result<Self> {
        let source = Path::new("<embedded>");
        if config.feature_dim == 0
            || config.train_houses == 0
            || config.unseen_houses == 0
            || config.instructions_per_path == 0
            || config.train_instructions_per_path == 0
        {
            return Err(Error::invalid(
                source,
                "feature_dim, train_houses, unseen_houses, instructions_per_path and train_instructions_per_path \
                 must be positive",
            ));
        }
        let total = config.train_houses + config.unseen_houses;
        let houses: Vec<House> = (0..total)
            .map(|i| House::generate(&house_scan(config, i), &mut stream(config.seed, house_stream(config, i), 1)))
            .collect();
        let codebook = Codebook::new(config.feature_dim);
        let mut features = FeatureStore::new(config.feature_dim);
        features.set_metadata("source", "embedded");
        features.set_metadata("seed", &config.seed.to_string());
        for (i, house) in houses.iter().enumerate() {
            let mut rng = stream(config.seed, house_stream(config, i), 2);
            for (v, viewpoint) in house.viewpoints.iter().enumerate() {
                let f = vision::viewpoint_features(house, v, &codebook, config.noise, &mut rng);
                features.insert(&house.scan, &viewpoint.id, &f)?;
            }
        }
        let mut splits: BTreeMap<String, Vec<R2rPath>> = BTreeMap::new();
        let mut next_id = 1u64;
        for (i, house) in houses.iter().enumerate() {
            if i == config.train_houses {
                // unseen paths are numbered on their own, so their instruction ids do not
                // depend on the number of train houses either
                next_id = UNSEEN_PATH_IDS;
            }
            let scene = Scene::new(NavGraph::from_records(&house.scan, &house.connectivity(), source)?);
            let mut rng = stream(config.seed, house_stream(config, i), 3);
            let mut text_rng = stream(config.seed, house_stream(config, i), 4);
            let mut make = |start: NodeId, goal: NodeId, rng: &mut Pcg64Mcg| -> R2rPath {
                let nodes = scene.paths.path(start, goal).unwrap_or_default();
                let heading = (rng.random_range(0.0..std::f64::consts::TAU) * 1000.0).round() / 1000.0;
                let indices: Vec<usize> = nodes.iter().map(|&n| n as usize).collect();
                let instructions = (0..config.instructions_per_path)
                    .map(|_| instructions::describe(house, &indices, heading, &mut text_rng))
                    .collect();
                let path_id = next_id;
                next_id += 1;
                R2rPath {
                    distance: Some((scene.paths.distance(start, goal) * 100.0).round() / 100.0),
                    scan: house.scan.clone(),
                    path_id,
                    path: nodes.iter().map(|&n| scene.graph.id(n).to_string()).collect(),
                    heading,
                    instructions,
                }
            };
            if i < config.train_houses {
                let starts = pick_starts(house, &scene, config.train_starts_per_house, &mut rng);
                let mut used: HashSet<(NodeId, NodeId)> = HashSet::new();
                for &start in &starts {
                    for goal in pick_goals(house, &scene, start, config.goals_per_start, &HashSet::new(), &mut rng) {
                        used.insert((start, goal));
                        let mut p = make(start, goal, &mut rng);
                        p.instructions.truncate(config.train_instructions_per_path);
                        splits.entry("train".into()).or_default().push(p);
                    }
                }
                // val_seen: train starts with goals not used from that start in train.
                let mut made = 0;
                let mut attempts = 0;
                while made < config.val_seen_paths_per_house && attempts < 50 * config.val_seen_paths_per_house.max(1) {
                    attempts += 1;
                    let Some(&start) = starts.choose(&mut rng) else { break };
                    let exclude: HashSet<NodeId> = used.iter().filter(|(s, _)| *s == start).map(|&(_, g)| g).collect();
                    if let Some(goal) = pick_goals(house, &scene, start, 1, &exclude, &mut rng).into_iter().next() {
                        used.insert((start, goal));
                        let p = make(start, goal, &mut rng);
                        splits.entry("val_seen".into()).or_default().push(p);
                        made += 1;
                    }
                }
            } else {
                let per_start = config.goals_per_start.max(1);
                let starts =
                    pick_starts(house, &scene, config.val_unseen_paths_per_house.div_ceil(per_start), &mut rng);
                let mut made = 0;
                for &start in &starts {
                    for goal in pick_goals(house, &scene, start, per_start, &HashSet::new(), &mut rng) {
                        if made < config.val_unseen_paths_per_house {
                            let p = make(start, goal, &mut rng);
                            splits.entry("val_unseen".into()).or_default().push(p);
                            made += 1;
                        }
                    }
                }
            }
        }
        for split in ["train", "val_seen", "val_unseen"] {
            if splits.get(split).is_none_or(Vec::is_empty) {
                return Err(Error::invalid(
                    source,
                    format!("generation produced no {split} paths; use more houses or paths"),
                ));
            }
        }
        Ok(Self { config: config.clone(), houses, splits, features })
    }

    /// Connectivity records of every house, keyed by scan.
    pub fn connectivity(&self) -> BTreeMap<String, Vec<ConnectivityRecord>> {
        self.houses.iter().map(|h| (h.scan.clone(), h.connectivity())).collect()
    }

    /// The world of all houses.
    pub fn world(&self) -> Result<World> {
        World::from_records(&self.connectivity())
    }

    /// Writes the environment in R2R's layout: `connectivity/`, `tasks/R2R_<split>.json`,
    /// [`FEATURE_FILE`] and `embedded.json` (the generation parameters).
    pub fn write(&self, dir: &Path) -> Result<()> {
        let mut scans = Vec::new();
        for house in &self.houses {
            write_records(&connectivity_path(dir, &house.scan), &house.connectivity())?;
            scans.push(house.scan.clone());
        }
        write_scan_list(dir, &scans)?;
        for (split, paths) in &self.splits {
            write_task_file(&task_path(dir, split), paths)?;
        }
        self.features.save_safetensors(&dir.join(FEATURE_FILE))?;
        let config_path = dir.join("embedded.json");
        let config = serde_json::to_vec_pretty(&self.config).map_err(|e| Error::json(&config_path, e))?;
        write_file(&config_path, &config)
    }
}

/// Room viewpoints (not doorways) that have at least one valid goal.
fn pick_starts(house: &House, scene: &Scene, count: usize, rng: &mut impl Rng) -> Vec<NodeId> {
    let mut starts: Vec<NodeId> = (0..scene.graph.len() as NodeId)
        .filter(|&s| matches!(house.viewpoints[s as usize].place, Place::Room(_)))
        .filter(|&s| !valid_goals(house, scene, s).is_empty())
        .collect();
    starts.shuffle(rng);
    starts.truncate(count);
    starts
}

/// Goals reachable from `start` by a shortest path of 4–7 viewpoints and 5–20 m.
fn valid_goals(house: &House, scene: &Scene, start: NodeId) -> Vec<NodeId> {
    (0..scene.graph.len() as NodeId)
        .filter(|&g| matches!(house.viewpoints[g as usize].place, Place::Room(_)))
        .filter(|&g| {
            let d = scene.paths.distance(start, g);
            if !(MIN_LENGTH..=MAX_LENGTH).contains(&d) {
                return false;
            }
            scene.paths.path(start, g).is_some_and(|p| (MIN_VIEWPOINTS..=MAX_VIEWPOINTS).contains(&p.len()))
        })
        .collect()
}

/// Up to `count` distinct goals from `start`, not in `exclude`, preferring goals in
/// different rooms so that the start alone does not tell where to go.
fn pick_goals(
    house: &House,
    scene: &Scene,
    start: NodeId,
    count: usize,
    exclude: &HashSet<NodeId>,
    rng: &mut impl Rng,
) -> Vec<NodeId> {
    let mut goals: Vec<NodeId> =
        valid_goals(house, scene, start).into_iter().filter(|g| !exclude.contains(g)).collect();
    goals.shuffle(rng);
    let mut rooms_used: HashMap<usize, usize> = HashMap::new();
    let mut ranked: Vec<(usize, NodeId)> = goals
        .into_iter()
        .map(|g| {
            let seen = rooms_used.entry(house.room_of(g as usize)).or_insert(0);
            *seen += 1;
            (*seen, g)
        })
        .collect();
    ranked.sort_by_key(|&(rank, _)| rank);
    let mut goals: Vec<NodeId> = ranked.into_iter().map(|(_, g)| g).collect();
    goals.truncate(count);
    goals
}

/// How guessable goals are without the instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoalDiversity {
    /// Paths examined (of the reference split).
    pub paths: usize,
    /// Distinct start viewpoints.
    pub starts: usize,
    /// Mean number of distinct goals per start viewpoint.
    pub mean_goals_per_start: f64,
    /// Percentage of starts with two or more distinct goals.
    pub starts_with_several_goals: f64,
    /// Success rate (percent) on the evaluation split of an agent that ignores the
    /// instruction and walks to the reference split's most frequent goal for its start
    /// (or for its scan when the start is new).
    pub start_only_guess_sr: f64,
    /// Evaluation paths scored for that guess.
    pub guess_paths: usize,
}

/// Goal statistics of `reference` paths and the start-only guess on `evaluation` paths.
pub fn goal_diversity(world: &World, reference: &[R2rPath], evaluation: &[R2rPath]) -> Result<GoalDiversity> {
    let mut goals_by_start: HashMap<(&str, &str), HashMap<&str, usize>> = HashMap::new();
    let mut goals_by_scan: HashMap<&str, HashMap<&str, usize>> = HashMap::new();
    for p in reference.iter().filter(|p| p.path.len() > 1) {
        let goal = p.path[p.path.len() - 1].as_str();
        *goals_by_start.entry((p.scan.as_str(), p.path[0].as_str())).or_default().entry(goal).or_default() += 1;
        *goals_by_scan.entry(p.scan.as_str()).or_default().entry(goal).or_default() += 1;
    }
    let most_frequent = |counts: &HashMap<&str, usize>| -> Option<String> {
        counts.iter().max_by(|a, b| a.1.cmp(b.1).then_with(|| b.0.cmp(a.0))).map(|(g, _)| g.to_string())
    };
    let starts = goals_by_start.len();
    let total_goals: usize = goals_by_start.values().map(HashMap::len).sum();
    let several = goals_by_start.values().filter(|g| g.len() >= 2).count();
    let mut successes = 0usize;
    let mut scored = 0usize;
    for p in evaluation.iter().filter(|p| p.path.len() > 1) {
        let guess = goals_by_start
            .get(&(p.scan.as_str(), p.path[0].as_str()))
            .and_then(most_frequent)
            .or_else(|| goals_by_scan.get(p.scan.as_str()).and_then(most_frequent));
        let Some(guess) = guess else { continue };
        let scene = world.scene(&p.scan)?;
        let d = scene.paths.distance(scene.graph.node(&guess)?, scene.graph.node(&p.path[p.path.len() - 1])?);
        scored += 1;
        if d < crate::metrics::SUCCESS_RADIUS {
            successes += 1;
        }
    }
    Ok(GoalDiversity {
        paths: reference.len(),
        starts,
        mean_goals_per_start: if starts > 0 { total_goals as f64 / starts as f64 } else { 0.0 },
        starts_with_several_goals: if starts > 0 { 100.0 * several as f64 / starts as f64 } else { 0.0 },
        start_only_guess_sr: if scored > 0 { 100.0 * successes as f64 / scored as f64 } else { 0.0 },
        guess_paths: scored,
    })
}

/// How well an embedded split's instructions identify their goals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InstructionCeiling {
    /// Paths examined.
    pub paths: usize,
    /// Percentage of paths whose every consistent goal lies within the success radius of
    /// the true one (the instruction identifies the goal).
    pub identified: f64,
    /// Expected success rate (percent) of a privileged agent that reads the generator's
    /// structured description ([`instructions::signature`]: turn sides, kinds of the rooms
    /// left, crossed and entered, the goal's landmark and its distance) and walks to a goal
    /// drawn uniformly among the valid goals from the start with the same description.
    pub privileged_sr: f64,
    /// Mean number of consistent goals per path.
    pub mean_consistent_goals: f64,
}

impl EmbeddedEnv {
    /// The instruction ceiling of `split`: how often the instruction, read perfectly,
    /// identifies the goal.
    pub fn instruction_ceiling(&self, split: &str) -> Result<InstructionCeiling> {
        let source = Path::new("<embedded>");
        let paths = self.splits.get(split).map(Vec::as_slice).unwrap_or_default();
        let mut scenes: HashMap<&str, (usize, Scene)> = HashMap::new();
        for (i, house) in self.houses.iter().enumerate() {
            let scene = Scene::new(NavGraph::from_records(&house.scan, &house.connectivity(), source)?);
            scenes.insert(house.scan.as_str(), (i, scene));
        }
        let (mut identified, mut expected, mut consistent) = (0.0, 0.0, 0.0);
        for p in paths {
            let Some((h, scene)) = scenes.get(p.scan.as_str()) else {
                return Err(Error::invalid(source, format!("path {} names unknown scan {}", p.path_id, p.scan)));
            };
            let house = &self.houses[*h];
            let node = |id: &str| scene.graph.node(id);
            let (start, goal) = (node(&p.path[0])?, node(&p.path[p.path.len() - 1])?);
            let indices = |nodes: &[NodeId]| nodes.iter().map(|&n| n as usize).collect::<Vec<_>>();
            let route_of = |g: NodeId| scene.paths.path(start, g).map(|nodes| indices(&nodes));
            let Some(truth) = route_of(goal) else { continue };
            let want = instructions::signature(house, &truth, p.heading);
            let goals: Vec<NodeId> = valid_goals(house, scene, start)
                .into_iter()
                .filter(|&g| route_of(g).is_some_and(|r| instructions::signature(house, &r, p.heading) == want))
                .collect();
            let near =
                goals.iter().filter(|&&g| scene.paths.distance(g, goal) < crate::metrics::SUCCESS_RADIUS).count();
            let n = goals.len().max(1);
            identified += f64::from(u8::from(near == goals.len()));
            expected += near as f64 / n as f64;
            consistent += goals.len() as f64;
        }
        let count = paths.len().max(1) as f64;
        Ok(InstructionCeiling {
            paths: paths.len(),
            identified: 100.0 * identified / count,
            privileged_sr: 100.0 * expected / count,
            mean_consistent_goals: consistent / count,
        })
    }
}
