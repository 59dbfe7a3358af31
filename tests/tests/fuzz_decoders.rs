//! Property-based fuzzing of every decoder that reads bytes a peer or a file could get
//! wrong: gRPC messages through the `TryFrom` validation they pass at the edge, replay segments,
//! weight chunks, checkpoint state files, feature files and R2R JSON. Random and mutated
//! valid inputs never panic, and every failure is an error naming what was wrong (the
//! message and field, or the file).

use std::path::Path;

use bytes::Bytes;
use proptest::prelude::*;
use prost::Message;
use vlngpt_proto::pb;
use vlngpt_tests::{synthetic_insert, synthetic_record};

/// Up to eight edits of a valid input: flip a byte, delete one, insert one; then maybe cut.
fn mutations() -> impl Strategy<Value = (Vec<(prop::sample::Index, u8, u8)>, Option<prop::sample::Index>)> {
    (
        prop::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..3), 1..8),
        any::<Option<prop::sample::Index>>(),
    )
}

fn mutate(valid: &[u8], (edits, cut): &(Vec<(prop::sample::Index, u8, u8)>, Option<prop::sample::Index>)) -> Vec<u8> {
    let mut b = valid.to_vec();
    for (at, byte, op) in edits {
        if b.is_empty() {
            b.push(*byte);
            continue;
        }
        let i = at.index(b.len());
        match op {
            0 => b[i] ^= byte | 1,
            1 => {
                b.remove(i);
            }
            _ => b.insert(i, *byte),
        }
    }
    if let Some(c) = cut {
        let n = c.index(b.len() + 1);
        b.truncate(n);
    }
    b
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).expect("write");
    p
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    /// What a shard does with an insert: prost decoding (the codec), then validation.
    #[test]
    fn insert_requests(m in mutations(), random in prop::collection::vec(any::<u8>(), 0..300)) {
        let valid = synthetic_insert("fuzz", 7, 2, 4).encode_to_vec();
        for bytes in [mutate(&valid, &m), random] {
            if let Ok(req) = pb::InsertRequest::decode(bytes.as_slice()) {
                if let Err(e) = vlngpt_replay::store::Item::from_insert(&req) {
                    let text = e.to_string();
                    prop_assert!(
                        text.contains("InsertRequest") || text.contains("Trajectory") || text.contains("trajectory"),
                        "{text}"
                    );
                }
            }
        }
    }

    /// Trajectory payloads: zstd, prost, then field validation.
    #[test]
    fn trajectories(m in mutations()) {
        let valid = vlngpt_proto::codec::encode_trajectory(&synthetic_record("fuzz", 3, 1, 6));
        let bytes = mutate(&valid, &m);
        if let Err(e) = vlngpt_proto::codec::decode_trajectory(&bytes) {
            let text = e.to_string();
            prop_assert!(text.contains("trajectory") || text.contains("Trajectory"), "{text}");
        }
        // the uncompressed message too
        let raw = pb::Trajectory::from(&synthetic_record("fuzz", 3, 1, 6)).encode_to_vec();
        if let Ok(msg) = pb::Trajectory::decode(mutate(&raw, &m).as_slice()) {
            if let Err(e) = vlngpt_policy::trajectory::TrajectoryRecord::try_from(msg) {
                prop_assert!(e.to_string().contains("Trajectory"), "{e}");
            }
        }
    }

    /// Scan filters.
    #[test]
    fn scan_requests(random in prop::collection::vec(any::<u8>(), 0..80), m in mutations()) {
        let valid = pb::ScanRequest {
            schema_version: vlngpt_proto::SCHEMA_VERSION,
            min_return: Some(0.5),
            instr_id: "3_0".into(),
            ..Default::default()
        }
        .encode_to_vec();
        for bytes in [random, mutate(&valid, &m)] {
            if let Ok(req) = pb::ScanRequest::decode(bytes.as_slice()) {
                if let Err(e) = vlngpt_replay::inspect::Filter::try_from(&req) {
                    prop_assert!(e.to_string().contains("ScanRequest"), "{e}");
                }
            }
        }
    }

    /// The other requests, through the `TryFrom` their handlers call.
    #[test]
    fn requests(random in prop::collection::vec(any::<u8>(), 0..80), m in mutations()) {
        let sample = pb::SampleRequest { schema_version: vlngpt_proto::SCHEMA_VERSION, batch_size: 8, sampler: 2, ..Default::default() };
        let stats = pb::ActorStats {
            schema_version: vlngpt_proto::SCHEMA_VERSION,
            actor_id: "a@1".into(),
            success_rate: 0.5,
            ..Default::default()
        };
        let sub = pb::SubscribeRequest { schema_version: vlngpt_proto::SCHEMA_VERSION, actor_id: "a@1".into(), have_version: 2 };
        for bytes in [random.clone(), mutate(&sample.encode_to_vec(), &m)] {
            if let Ok(r) = pb::SampleRequest::decode(bytes.as_slice()) {
                if let Err(e) = vlngpt_proto::requests::SampleQuery::try_from(&r) {
                    prop_assert!(e.to_string().contains("SampleRequest"), "{e}");
                }
            }
        }
        for bytes in [random.clone(), mutate(&stats.encode_to_vec(), &m)] {
            if let Ok(r) = pb::ActorStats::decode(bytes.as_slice()) {
                if let Err(e) = vlngpt_proto::requests::ActorReport::try_from(&r) {
                    prop_assert!(e.to_string().contains("ActorStats"), "{e}");
                }
            }
        }
        for bytes in [random, mutate(&sub.encode_to_vec(), &m)] {
            if let Ok(r) = pb::SubscribeRequest::decode(bytes.as_slice()) {
                if let Err(e) = vlngpt_proto::requests::Subscription::try_from(&r) {
                    prop_assert!(e.to_string().contains("SubscribeRequest"), "{e}");
                }
            }
        }
    }

    /// Weight chunks: a mutated chunk anywhere in a version's stream is refused by name, and
    /// a version is only ever completed with the right length and checksum.
    #[test]
    fn weight_chunks(which in 0usize..3, m in mutations(), data in prop::collection::vec(any::<u8>(), 1..3000)) {
        let crc = crc32fast::hash(&data);
        let pieces: Vec<&[u8]> = data.chunks(data.len().div_ceil(3)).collect();
        let chunks: Vec<pb::WeightChunk> = pieces
            .iter()
            .enumerate()
            .map(|(i, d)| pb::WeightChunk {
                schema_version: vlngpt_proto::SCHEMA_VERSION,
                version: 4,
                index: i as u32,
                count: pieces.len() as u32,
                total_bytes: data.len() as u64,
                crc32: crc,
                dtype: "float32".into(),
                data: Bytes::copy_from_slice(d),
            })
            .collect();
        let which = which % chunks.len();
        let mut assembly = vlngpt_proto::weights::Assembly::default();
        let mut done = None;
        for (i, c) in chunks.iter().enumerate() {
            let c = if i == which {
                match pb::WeightChunk::decode(mutate(&c.encode_to_vec(), &m).as_slice()) {
                    Ok(c) => c,
                    Err(_) => break,
                }
            } else {
                c.clone()
            };
            match assembly.push(c) {
                Ok(Some(w)) => done = Some(w),
                Ok(None) => {}
                Err(e) => {
                    prop_assert!(e.contains("WeightChunk"), "{e}");
                    break;
                }
            }
        }
        if let Some(w) = done {
            prop_assert_eq!(crc32fast::hash(&w.data), w.crc32);
            prop_assert_eq!(w.data.len() as u64, chunks[0].total_bytes);
        }
    }

    /// Replay segments: any bytes in a segment file give a report, never a panic; every
    /// byte is in a record or a damaged range named by offset.
    #[test]
    fn replay_segments(m in mutations()) {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = vlngpt_replay::config::ShardConfig {
            dir: Some(dir.path().to_path_buf()),
            ..Default::default()
        };
        let (mut store, _) = vlngpt_replay::store::Store::open(config.clone()).expect("open");
        for seq in 1..=4 {
            let req = synthetic_insert("fuzz", seq, 1, 3);
            let item = vlngpt_replay::store::Item::from_insert(&req).expect("valid");
            store.insert_batch(vec![(item, req.encode_to_vec().into())]).expect("insert");
        }
        drop(store);
        let path = vlngpt_replay::wal::segment_path(dir.path(), 1);
        let valid = std::fs::read(&path).expect("read");
        std::fs::write(&path, mutate(&valid, &m)).expect("write");
        let log = vlngpt_replay::recovery::read_log_dir(dir.path()).expect("reading never fails on content");
        prop_assert!(log.items.len() <= 4);
        for s in &log.segments {
            for d in s.problems() {
                prop_assert!(!d.reason.is_empty() && d.offset <= s.file_bytes);
            }
        }
        // and a shard opens on it
        let (store, rec) = vlngpt_replay::store::Store::open(config).expect("serve opens damaged logs");
        prop_assert_eq!(store.items().count(), log.items.len());
        prop_assert_eq!(rec.damage.len(), log.segments.iter().map(|s| s.problems().len()).sum::<usize>());
    }

    /// Checkpoint state files (`state.json`, `pretrain.json`, `online.json`, `published.json`).
    #[test]
    fn checkpoint_state_files(m in mutations()) {
        let dir = tempfile::tempdir().expect("tempdir");
        let (state, pretrain) = checkpoint_files();
        write(dir.path(), "state.json", &mutate(state.as_bytes(), &m));
        if let Err(e) = vlngpt_learner::checkpoint::read_state(dir.path()) {
            prop_assert!(e.to_string().contains(&dir.path().display().to_string()), "{e}");
        }
        // layout 2, read and converted
        let v2 = include_str!("../../learner/tests/fixtures/state-v2.json");
        let old = tempfile::tempdir().expect("tempdir");
        write(old.path(), "state.json", &mutate(v2.as_bytes(), &m));
        if let Err(e) = vlngpt_learner::checkpoint::read_state(old.path()) {
            prop_assert!(e.to_string().contains("state.json"), "{e}");
        }
        if let Err(e) = vlngpt_learner::checkpoint::read_pretrain_state(old.path()) {
            prop_assert!(e.to_string().contains("state.json"), "{e}");
        }
        write(dir.path(), "pretrain.json", &mutate(pretrain.as_bytes(), &m));
        if let Err(e) = vlngpt_learner::checkpoint::read_pretrain_state(dir.path()) {
            prop_assert!(e.to_string().contains("pretrain.json"), "{e}");
        }
        let online = r#"{"step":12,"version":6,"log_temperature":-2.3,"temperature_m":0.0,"temperature_v":0.0,"config":{}}"#;
        write(dir.path(), "online.json", &mutate(online.as_bytes(), &m));
        if let Err(e) = vlngpt_learner::online::read_online_state(dir.path()) {
            prop_assert!(e.to_string().contains("online.json"), "{e}");
        }
        write(dir.path(), "published.json", &mutate(br#"{"version": 17}"#, &m));
        if let Err(e) = vlngpt_learner::checkpoint::published_version(dir.path()) {
            prop_assert!(e.to_string().contains("published.json"), "{e}");
        }
    }

    /// View feature files.
    #[test]
    fn feature_files(m in mutations()) {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut store = vlngpt_common::features::FeatureStore::new(4);
        store.insert("scanA", "vp1", &[0.5; 36 * 4]).expect("insert");
        store.insert("scanA", "vp2", &[0.25; 36 * 4]).expect("insert");
        let good = dir.path().join("good.safetensors");
        store.save_safetensors(&good).expect("save");
        let valid = std::fs::read(&good).expect("read");
        let bad = write(dir.path(), "bad.safetensors", &mutate(&valid, &m));
        if let Err(e) = vlngpt_common::features::FeatureStore::load_safetensors(&bad) {
            prop_assert!(e.to_string().contains("bad.safetensors"), "{e}");
        }
    }

    /// R2R task and connectivity JSON.
    #[test]
    fn r2r_json(m in mutations()) {
        let dir = tempfile::tempdir().expect("tempdir");
        let task = r#"[{"distance": 9.5, "scan": "scanA", "path_id": 12, "path": ["a", "b", "c"], "heading": 1.25, "instructions": ["Walk past the sofa and stop at the door."]}]"#;
        let p = write(dir.path(), "R2R_fuzz.json", &mutate(task.as_bytes(), &m));
        if let Err(e) = vlngpt_common::r2r::read_task_file(&p) {
            prop_assert!(e.to_string().contains("R2R_fuzz.json"), "{e}");
        }
        let conn = r#"[{"image_id": "a", "pose": [1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1], "included": true, "visible": [false, true], "unobstructed": [false, true], "height": 1.5}, {"image_id": "b", "pose": [1,0,0,2,0,1,0,0,0,0,1,0,0,0,0,1], "included": true, "visible": [true, false], "unobstructed": [true, false], "height": 1.5}]"#;
        let p = write(dir.path(), "scanA_connectivity.json", &mutate(conn.as_bytes(), &m));
        if let Err(e) = vlngpt_common::connectivity::read_records(&p) {
            prop_assert!(e.to_string().contains("scanA_connectivity.json"), "{e}");
        }
    }
}

/// A real `state.json` and `pretrain.json` of a tiny checkpoint (made once).
fn checkpoint_files() -> (String, String) {
    static STATE: std::sync::OnceLock<(String, String)> = std::sync::OnceLock::new();
    STATE
        .get_or_init(|| {
            use vlngpt_policy::text::TextEncoder;
            let dir = tempfile::tempdir().expect("tempdir");
            let data = vlngpt_common::dataset::NavData::load(&vlngpt_common::dataset::DataSource::Embedded(
                vlngpt_common::embedded::EmbeddedConfig::default(),
            ))
            .expect("embedded");
            let encoder = vlngpt_policy::text::hash::HashEncoder::new(16);
            let texts = vlngpt_tests::embed_all(&data, &encoder);
            let config = vlngpt_learner::pretrain::PretrainConfig::for_preset(vlngpt_policy::config::Preset::Tiny);
            let pre = vlngpt_learner::pretrain::Pretrainer::new(
                &data,
                texts,
                &encoder.identity(),
                config,
                vlngpt_common::sim::SimConfig::default(),
                tch::Device::Cpu,
            )
            .expect("pretrainer");
            pre.save(dir.path()).expect("save");
            let read = |name: &str| std::fs::read_to_string(dir.path().join(name)).expect(name);
            (read("state.json"), read("pretrain.json"))
        })
        .clone()
}
