//! Helpers shared by the integration tests: locating the R2R reference data (required
//! when `CI=true`), and small hand-built scenes for exact metric and reward cases.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use std::collections::HashMap;

use vlngpt_common::connectivity::ConnectivityRecord;
use vlngpt_common::dataset::NavData;
use vlngpt_common::embedded::{EmbeddedConfig, EmbeddedEnv};
use vlngpt_common::graph::NavGraph;
use vlngpt_common::r2r::{Episode, NavEpisode};
use vlngpt_common::scene::Scene;

/// The R2R data directory: `$VLNGPT_R2R_DIR`, else `../shared/data/r2r` beside the
/// workspace. `None` (test skipped) when it is missing, except under `CI=true`, where a
/// missing directory fails the test.
pub fn r2r_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("VLNGPT_R2R_DIR").map(PathBuf::from).unwrap_or_else(|| {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("..").join("shared").join("data").join("r2r")
    });
    if dir.join("connectivity").is_dir() {
        return Some(dir);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("R2R data not found at {} (required when CI=true; set VLNGPT_R2R_DIR)", dir.display());
    }
    eprintln!("skipping: R2R data not found at {}", dir.display());
    None
}

/// A connectivity record at `position` with the given unobstructed flags.
pub fn record(id: &str, position: [f64; 3], unobstructed: Vec<bool>) -> ConnectivityRecord {
    let [x, y, z] = position;
    ConnectivityRecord {
        image_id: id.to_string(),
        pose: vec![1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0],
        included: true,
        visible: unobstructed.clone(),
        unobstructed,
        height: Some(1.5),
    }
}

/// Records of viewpoints at `positions` joined by undirected `edges`; ids "v0", "v1", ...
pub fn records(positions: &[[f64; 3]], edges: &[(usize, usize)]) -> Vec<ConnectivityRecord> {
    let n = positions.len();
    let mut open = vec![vec![false; n]; n];
    for &(a, b) in edges {
        open[a][b] = true;
        open[b][a] = true;
    }
    positions.iter().zip(open).enumerate().map(|(i, (p, row))| record(&format!("v{i}"), *p, row)).collect()
}

/// A scene built from positions and edges (scan "test").
pub fn scene(positions: &[[f64; 3]], edges: &[(usize, usize)]) -> Arc<Scene> {
    let graph = NavGraph::from_records("test", &records(positions, edges), Path::new("<test>"))
        .expect("hand-built graphs are valid");
    Arc::new(Scene::new(graph))
}

/// An episode on `scene` following `path` (node indices), starting with `heading`.
pub fn episode(scene: &Arc<Scene>, instr_id: &str, path: &[u32], heading: f64) -> Arc<NavEpisode> {
    let ids: Vec<String> = path.iter().map(|&n| scene.graph.id(n).to_string()).collect();
    let episode = Episode {
        instr_id: instr_id.to_string(),
        path_id: 0,
        scan: "test".into(),
        path: ids,
        heading,
        distance: None,
        instruction: String::new(),
    };
    Arc::new(NavEpisode::new(episode, scene.clone(), path.to_vec()))
}

/// Asserts two floats agree to `tol`.
#[track_caller]
pub fn assert_close(actual: f64, expected: f64, tol: f64) {
    assert!((actual - expected).abs() <= tol, "expected {expected}, got {actual} (tolerance {tol})");
}

/// A small embedded environment (`train_houses` + `unseen_houses`, features `feature_dim` wide).
pub fn small_embedded(train_houses: usize, unseen_houses: usize, feature_dim: usize) -> NavData {
    // 8 val_seen paths per house (the default environment, with 72 houses, uses 3): enough
    // episodes in a few houses for the tests' comparisons
    let config = EmbeddedConfig {
        train_houses,
        unseen_houses,
        feature_dim,
        val_seen_paths_per_house: 8,
        ..EmbeddedConfig::default()
    };
    NavData::from_embedded(&EmbeddedEnv::generate(&config).expect("generates")).expect("loads")
}

/// Instruction embeddings of every episode of every split (no cache).
pub fn embed_all(data: &NavData, encoder: &dyn vlngpt_policy::text::TextEncoder) -> HashMap<String, Vec<f32>> {
    let episodes: Vec<Episode> = data.instruction_episodes(|_| true).expect("episodes");
    let refs: Vec<&Episode> = episodes.iter().collect();
    vlngpt_policy::text::cache::embed_episodes(encoder, &refs, None).expect("embeds")
}

/// A synthetic trajectory record of `steps` steps (for replay tests).
pub fn synthetic_record(
    actor: &str,
    sequence: u64,
    version: u64,
    steps: usize,
) -> vlngpt_policy::trajectory::TrajectoryRecord {
    use vlngpt_policy::trajectory::{EpisodeOutcome, RecordedStep, TrajectoryRecord};
    TrajectoryRecord {
        episode_id: vlngpt_policy::trajectory::episode_id(actor, sequence),
        actor_id: actor.into(),
        sequence,
        policy_version: version,
        instr_id: format!("{sequence}_0"),
        scan: "scanA".into(),
        target_return: 4.0,
        steps: (0..steps)
            .map(|i| RecordedStep {
                viewpoint: format!("viewpoint{i:04}"),
                heading: 0.25 * i as f64,
                elevation: 0.0,
                candidates: vec!["viewpointa".into(), "viewpointb".into(), "viewpointc".into()],
                action: (i % 4) as u32,
                reward: 0.5,
                log_prob: -1.1,
                entropy: 1.2,
            })
            .collect(),
        outcome: EpisodeOutcome {
            spl: if sequence.is_multiple_of(2) { 0.75 } else { 0.0 },
            success: sequence.is_multiple_of(2),
            nav_error: 2.0,
            path_length: 8.0,
            total_return: 0.5 * steps as f32,
        },
        offline: false,
    }
}

/// The project's venv Python (created by scripts/setup.sh); required when CI=true, else
/// `None` (the caller skips) when it is missing.
pub fn venv_python() -> Option<PathBuf> {
    let python = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    if python.exists() {
        return Some(python);
    }
    assert!(std::env::var("CI").map_or(true, |v| v != "true"), "the venv Python is required when CI=true");
    eprintln!("skipping: no .venv (run scripts/setup.sh)");
    None
}

/// The insert request of [`synthetic_record`] (`actor`, `sequence`, policy `version`,
/// `steps` steps), as an actor would send it.
pub fn synthetic_insert(actor: &str, sequence: u64, version: u64, steps: usize) -> vlngpt_proto::pb::InsertRequest {
    let r = synthetic_record(actor, sequence, version, steps);
    vlngpt_proto::pb::InsertRequest {
        schema_version: vlngpt_proto::SCHEMA_VERSION,
        actor_id: r.actor_id.clone(),
        sequence,
        trajectory: vlngpt_proto::codec::encode_trajectory(&r).into(),
        retry: false,
    }
}

/// Spawns a server command that was told to listen on port 0 (`--listen 127.0.0.1:0`) and
/// prints `... listening on <address>` on stdout once bound, as `vlngpt replay serve`,
/// `vlngpt-replay` and `vlngpt learner` do; returns the child and `http://<address>`. The
/// port is the server's own: nothing is bound, dropped and reused.
pub fn spawn_listening(cmd: &mut std::process::Command) -> (std::process::Child, String) {
    use std::io::{BufRead, BufReader};
    let mut child = cmd.stdout(std::process::Stdio::piped()).spawn().expect("spawn the server");
    let mut reader = BufReader::new(child.stdout.take().expect("stdout"));
    let mut line = String::new();
    loop {
        line.clear();
        let n = reader.read_line(&mut line).expect("read the server's stdout");
        assert!(n > 0, "the server exited before listening");
        if line.contains("listening on") {
            break;
        }
    }
    // keep draining stdout so the server never blocks on a full pipe
    std::thread::spawn(move || for _ in reader.lines() {});
    let addr = line.trim().rsplit(' ').next().expect("address").to_string();
    (child, format!("http://{addr}"))
}

/// A client of the replay shard at `addr` (`http://...`), once it answers `Info` (within
/// 30 s).
pub async fn connect_replay(addr: &str) -> vlngpt_proto::pb::replay_client::ReplayClient<tonic::transport::Channel> {
    use vlngpt_proto::pb;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    loop {
        if let Ok(mut c) = pb::replay_client::ReplayClient::connect(addr.to_string()).await {
            if c.info(pb::InfoRequest { schema_version: vlngpt_proto::SCHEMA_VERSION }).await.is_ok() {
                return c;
            }
        }
        assert!(std::time::Instant::now() < deadline, "replay did not come up at {addr}");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

/// An insert whose compressed trajectory takes about `kib` KiB: viewpoint names of random
/// letters (which compress to about 0.6 bytes each), for tests of byte limits and full disks.
pub fn bulky_insert(actor: &str, sequence: u64, kib: usize) -> vlngpt_proto::pb::InsertRequest {
    let mut r = synthetic_record(actor, sequence, 1, 1);
    let template = r.steps[0].clone();
    let mut state = sequence.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut noise = || {
        (0..200)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (b'a' + (state % 26) as u8) as char
            })
            .collect::<String>()
    };
    let letters = kib * 1024 * 10 / 6;
    r.steps = (0..letters.div_ceil(9 * 200))
        .map(|_| {
            let mut s = template.clone();
            s.viewpoint = noise();
            s.candidates = (0..8).map(|_| noise()).collect();
            s.action = 0;
            s
        })
        .collect();
    vlngpt_proto::pb::InsertRequest {
        schema_version: vlngpt_proto::SCHEMA_VERSION,
        actor_id: r.actor_id.clone(),
        sequence,
        trajectory: vlngpt_proto::codec::encode_trajectory(&r).into(),
        retry: false,
    }
}

/// PEM files of a throwaway certificate authority and a server certificate it signed.
#[derive(Debug, Clone)]
pub struct TestCerts {
    /// The CA certificate clients trust.
    pub ca: PathBuf,
    /// The server certificate.
    pub cert: PathBuf,
    /// The server key.
    pub key: PathBuf,
}

/// Writes a fresh CA and a server certificate for `names` into `dir`.
pub fn write_test_certs(dir: &Path, names: &[&str]) -> TestCerts {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
    std::fs::create_dir_all(dir).expect("cert dir");
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).expect("ca params");
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().expect("ca key")).expect("ca");
    let key = KeyPair::generate().expect("key");
    let params = CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>()).expect("params");
    let cert = params.signed_by(&key, &ca).expect("sign");
    let out = TestCerts { ca: dir.join("ca.crt"), cert: dir.join("tls.crt"), key: dir.join("tls.key") };
    std::fs::write(&out.ca, ca.pem()).expect("write ca");
    std::fs::write(&out.cert, cert.pem()).expect("write cert");
    std::fs::write(&out.key, key.serialize_pem()).expect("write key");
    out
}
