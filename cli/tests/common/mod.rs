//! What the multi-process tests share: a restartable process of a local cluster.

#![allow(dead_code)]

use std::fs::OpenOptions;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// One process of the cluster, restartable on the port it first got.
pub struct Proc {
    pub name: String,
    pub args: Vec<String>,
    /// `--listen` value once known (None: not a server).
    pub port: Option<u16>,
    pub log: PathBuf,
    pub child: Option<Child>,
}

impl Proc {
    pub fn spawn(&mut self) {
        let log = OpenOptions::new().create(true).append(true).open(&self.log).expect("log file");
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_vlngpt"));
        cmd.args(&self.args).env("RUST_LOG", "info").stderr(Stdio::from(log));
        let listen = self.port.map(|p| format!("127.0.0.1:{p}"));
        if let Some(l) = &listen {
            cmd.args(["--listen", l]);
        } else if self.is_server() {
            cmd.args(["--listen", "127.0.0.1:0"]);
        }
        cmd.stdout(if self.is_server() { Stdio::piped() } else { Stdio::null() });
        let mut child = cmd.spawn().expect("spawn");
        if self.is_server() {
            // the first stdout line naming the address (servers print it before serving)
            let out = child.stdout.take().expect("stdout");
            let mut reader = BufReader::new(out);
            let mut line = String::new();
            loop {
                line.clear();
                let n = reader.read_line(&mut line).expect("stdout");
                assert!(n > 0, "{} exited before listening; its log: {}", self.name, tail(&self.log));
                if line.contains("listening on") {
                    break;
                }
            }
            let addr = line.trim().rsplit(' ').next().expect("address");
            let port: u16 = addr.rsplit(':').next().and_then(|p| p.parse().ok()).expect("port");
            self.port = Some(port);
            // keep draining stdout so the process never blocks on a full pipe
            std::thread::spawn(move || for _ in reader.lines() {});
        }
        self.child = Some(child);
    }

    pub fn is_server(&self) -> bool {
        self.args.first().is_some_and(|a| a == "replay" || a == "learner")
    }

    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    pub fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port.expect("port known"))
    }
}

pub fn tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(20)..].join("\n")
}

/// Where a test cluster's processes find each other and write.
pub struct ClusterPaths<'a> {
    /// The test's directory: logs, ack logs.
    pub root: &'a Path,
    /// The pre-trained starting checkpoint.
    pub init: &'a Path,
    /// Instruction cache shared by the processes.
    pub cache: &'a Path,
    /// `--replay` (comma-separated shard endpoints).
    pub replay: &'a str,
}

fn s(x: &str) -> String {
    x.to_string()
}

fn path(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// A learner fine-tuning the tiny `init` policy with the hash encoder, publishing every
/// `publish_every` steps and checkpointing every `checkpoint_every` (0: never) into
/// `run_dir`.
pub fn learner(paths: &ClusterPaths, run_dir: &Path, publish_every: u32, checkpoint_every: u32) -> Proc {
    let args = [
        "learner",
        "--encoder",
        "hash",
        "--hash-dim",
        "32",
        "--device",
        "cpu",
        "--online-iterations",
        "1000000",
        "--online-batch-size",
        "8",
        "--online-eval-every",
        "0",
        "--seed-trajectories",
        "0",
        "--max-policy-lag",
        "1000000",
    ]
    .map(s)
    .into_iter()
    .chain([
        s("--publish-every"),
        publish_every.to_string(),
        s("--online-checkpoint-every"),
        checkpoint_every.to_string(),
    ])
    .chain([s("--init"), path(paths.init), s("--replay"), s(paths.replay), s("--run-dir"), path(run_dir)])
    .chain([s("--cache-dir"), path(paths.cache)])
    .collect();
    Proc { name: s("learner"), args, port: None, log: paths.root.join("learner.log"), child: None }
}

/// Actor `i` (`<name>-<i>`, seed `i`, `slots` environment slots), logging what replay
/// acknowledged to `acks-<i>.log` in the root.
pub fn actor(paths: &ClusterPaths, learner: &str, name: &str, i: usize, slots: usize) -> Proc {
    let args = vec![
        s("actor"),
        s("--name"),
        format!("{name}-{i}"),
        s("--encoder"),
        s("hash"),
        s("--hash-dim"),
        s("32"),
        s("--slots"),
        slots.to_string(),
        s("--seed"),
        i.to_string(),
        s("--learner"),
        s(learner),
        s("--replay"),
        s(paths.replay),
        s("--cache-dir"),
        path(paths.cache),
        s("--ack-log"),
        path(&paths.root.join(format!("acks-{i}.log"))),
    ];
    Proc { name: format!("actor-{i}"), args, port: None, log: paths.root.join(format!("actor-{i}.log")), child: None }
}

/// A pre-trained starting point in `root/init`: the tiny preset, one step on the embedded
/// environment with the hash encoder (what the cluster tests test is the plumbing).
pub fn tiny_init(root: &Path) -> PathBuf {
    use vlngpt_policy::text::TextEncoder;
    let data = vlngpt_common::dataset::NavData::load(&vlngpt_common::dataset::DataSource::Embedded(
        vlngpt_common::embedded::EmbeddedConfig::default(),
    ))
    .expect("embedded data");
    let encoder = vlngpt_policy::text::hash::HashEncoder::new(32);
    let texts = vlngpt_tests::embed_all(&data, &encoder);
    let mut config = vlngpt_learner::pretrain::PretrainConfig::for_preset(vlngpt_policy::config::Preset::Tiny);
    config.batch_size = 8;
    let mut pre = vlngpt_learner::pretrain::Pretrainer::new(
        &data,
        texts,
        &encoder.identity(),
        config,
        vlngpt_common::sim::SimConfig::default(),
        tch::Device::Cpu,
    )
    .expect("pretrainer");
    pre.train_step().expect("step");
    let init = root.join("init");
    pre.save(&init).expect("save");
    init
}
