//! `vlngpt replay info/ls/show/stats/dump/verify` against a real shard process over gRPC
//! (with a token) and against its segment directory offline: filters select what they
//! say, `show` walks the trajectory, `dump` round-trips every field, `stats` draws PNG
//! and SVG, and `verify` finds a flipped byte and a torn tail at their offsets without
//! modifying any file.

use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use vlngpt_proto::security::SecuritySettings;
use vlngpt_replay::client::{InsertWriter, ShardInspector};
use vlngpt_tests::synthetic_record;

const TOKEN: &str = "inspect-token-0123";

fn vlngpt(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vlngpt")).args(args).env("VLNGPT_AUTH_TOKEN", TOKEN).output().expect("run vlngpt")
}

fn ok(args: &[&str]) -> String {
    let out = vlngpt(args);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "vlngpt {args:?} failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    stdout
}

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn file_digests(dir: &std::path::Path) -> Vec<(String, u32, u64)> {
    let mut out: Vec<_> = std::fs::read_dir(dir)
        .expect("read dir")
        .map(|e| {
            let p = e.expect("entry").path();
            let bytes = std::fs::read(&p).expect("read");
            (p.display().to_string(), crc32fast::hash(&bytes), bytes.len() as u64)
        })
        .collect();
    out.sort();
    out
}

#[test]
fn inspection_live_and_offline() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("segments");
    let (child, url) = vlngpt_tests::spawn_listening(
        Command::new(env!("CARGO_BIN_EXE_vlngpt"))
            .args(["replay", "serve", "--listen", "127.0.0.1:0", "--sync", "always", "--dir"])
            .arg(&dir)
            .env("VLNGPT_AUTH_TOKEN", TOKEN)
            .stderr(Stdio::null()),
    );
    let server = Server(child);
    let endpoint = url.trim_start_matches("http://").to_string();
    // twelve trajectories: versions 1..=3, even sequences succeed, lengths 2..=7
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let security = SecuritySettings { token: Some(TOKEN.into()), ..Default::default() }.client().expect("security");
    rt.block_on(async {
        let inspector = ShardInspector::new(&endpoint, Duration::from_secs(5), &security).expect("inspector");
        let deadline = Instant::now() + Duration::from_secs(20);
        while inspector.info().await.is_err() {
            assert!(Instant::now() < deadline, "replay did not start");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let cancel = tokio_util::sync::CancellationToken::new();
        let writer =
            InsertWriter::start(std::slice::from_ref(&endpoint), 64, Duration::from_secs(5), &security, cancel.clone())
                .expect("writer");
        for seq in 1..=12u64 {
            writer
                .send(&synthetic_record("actor-x", seq, 1 + (seq - 1) / 4, 2 + (seq as usize % 6)))
                .await
                .expect("send");
        }
        assert!(writer.drain(Duration::from_secs(20)).await, "inserts acknowledged");
        cancel.cancel();
        writer.close().await;
    });

    // live
    let info = ok(&["replay", "info", "--endpoint", &endpoint]);
    assert!(info.contains("trajectories        12 of"), "{info}");
    assert!(info.contains("policy versions     1 .. 3"), "{info}");
    let ls = ok(&["replay", "ls", "--endpoint", &endpoint, "--min-version", "2", "--outcome", "success"]);
    assert!(ls.contains("\n4 trajectories"), "versions 2-3 hold sequences 5..=12, four of them even:\n{ls}");
    assert!(ls.contains("actor-x:6 ") && !ls.contains("actor-x:7 ") && !ls.contains("actor-x:4 "), "{ls}");
    let one = ok(&["replay", "ls", "--endpoint", &endpoint, "--instr-id", "9_0"]);
    assert!(one.contains("1 trajectories") && one.contains("actor-x:9 "), "{one}");
    let show = ok(&["replay", "show", "actor-x:3", "--endpoint", &endpoint]);
    assert!(show.contains("trajectory actor-x:3"), "{show}");
    // not a house of the embedded environment: its text is not looked for there
    assert!(show.contains("pass --data-dir"), "{show}");
    assert!(show.contains("candidates: STOP, viewpointa, viewpointb, viewpointc"), "{show}");
    // a failure is conditioned on return 0 at every step, a success on its SPL (0.75)
    let rtg_of = |text: &str| -> Vec<String> {
        text.lines()
            .filter(|l| {
                let mut t = l.split_whitespace();
                t.next().is_some_and(|s| s.parse::<u32>().is_ok())
                    && t.next().is_some_and(|s| s.starts_with("viewpoint"))
            })
            .filter_map(|l| l.split_whitespace().rev().nth(2).map(str::to_string))
            .collect()
    };
    let rtg = rtg_of(&show);
    assert!(!rtg.is_empty() && rtg.iter().all(|r| r == "0.000"), "{show}");
    let success = ok(&["replay", "show", "actor-x:4", "--endpoint", &endpoint]);
    let rtg = rtg_of(&success);
    assert!(!rtg.is_empty() && rtg.iter().all(|r| r == "0.750"), "{success}");
    let episode =
        show.lines().next().and_then(|l| l.split("(episode ").nth(1)).expect("episode id").trim_end_matches(')');
    let by_episode = ok(&["replay", "show", episode, "--endpoint", &endpoint]);
    assert!(by_episode.starts_with("trajectory actor-x:3 "), "{by_episode}");
    let missing = vlngpt(&["replay", "show", "actor-x:99", "--endpoint", &endpoint]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no trajectory 'actor-x:99'"));
    let anonymous = Command::new(env!("CARGO_BIN_EXE_vlngpt"))
        .args(["replay", "info", "--endpoint", &endpoint])
        .env_remove("VLNGPT_AUTH_TOKEN")
        .output()
        .expect("run");
    assert!(!anonymous.status.success());
    assert!(String::from_utf8_lossy(&anonymous.stderr).contains("bearer token"), "{anonymous:?}");
    let live_dump = ok(&["replay", "dump", "--endpoint", &endpoint, "--max-return", "2.0"]);
    drop(server);

    // offline, on the same directory
    let info = ok(&["replay", "info", "--dir", dir.to_str().expect("utf8")]);
    assert!(info.contains("trajectories        12 (0 demonstrations, 6 successes)"), "{info}");
    assert!(info.contains("damaged segments    0"), "{info}");
    let offline_show = ok(&["replay", "show", "actor-x:3", "--dir", dir.to_str().expect("utf8")]);
    assert_eq!(offline_show.lines().next(), show.lines().next(), "{offline_show}");
    let dump = ok(&["replay", "dump", "--dir", dir.to_str().expect("utf8"), "--max-return", "2.0"]);
    // a reader that went away (`vlngpt replay ls | head`): a quiet exit with the shell's
    // broken-pipe status, not a panic or an error report
    for command in ["ls", "dump", "stats"] {
        let (reader, writer) = std::io::pipe().expect("pipe");
        drop(reader);
        let out = Command::new(env!("CARGO_BIN_EXE_vlngpt"))
            .args(["replay", command, "--dir", dir.to_str().expect("utf8")])
            .current_dir(tmp.path())
            .stdout(writer)
            .output()
            .expect("run vlngpt");
        assert_eq!(out.status.code(), Some(141), "{command}: {out:?}");
        assert!(out.stderr.is_empty(), "{command}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let parse = |text: &str| -> Vec<serde_json::Value> {
        text.lines().map(|l| serde_json::from_str(l).expect("json line")).collect()
    };
    let rows = parse(&dump);
    let without_offsets = |rows: &[serde_json::Value]| -> Vec<serde_json::Value> {
        rows.iter()
            .map(|r| {
                let mut r = r.clone();
                r.as_object_mut().expect("object").remove("offset");
                r
            })
            .collect()
    };
    assert_eq!(without_offsets(&rows), without_offsets(&parse(&live_dump)), "live and offline dumps agree");
    assert!(rows.iter().all(|r| r["offset"].as_u64().is_some()), "offline rows carry their log offsets");
    assert!(!rows.is_empty());
    for r in &rows {
        assert!(r["outcome"]["total_return"].as_f64().expect("return") <= 2.0);
        let steps = r["steps"].as_array().expect("steps");
        // the conditioning return is the outcome's SPL (0 for a failure) at every step
        let expected = if r["outcome"]["success"].as_bool().expect("success") { 0.75 } else { 0.0 };
        for s in steps {
            assert_eq!(s["return_to_go"].as_f64().expect("rtg"), expected);
        }
        // the newest version among the dumped trajectories is 3
        assert_eq!(r["policy_lag"].as_u64(), Some(3 - r["policy_version"].as_u64().expect("version")));
    }
    let png = tmp.path().join("stats.png");
    let stats = ok(&["replay", "stats", "--dir", dir.to_str().expect("utf8"), "--out", png.to_str().expect("utf8")]);
    assert!(stats.contains("12 trajectories") && stats.contains("policy lag"), "{stats}");
    assert!(std::fs::metadata(&png).expect("png").len() > 1000);
    assert!(std::fs::read_to_string(png.with_extension("svg")).expect("svg").contains("<svg"));

    // verify: clean, then a flipped byte in the first item and a torn tail
    let clean = vlngpt(&["replay", "verify", "--dir", dir.to_str().expect("utf8")]);
    assert!(clean.status.success(), "{}", String::from_utf8_lossy(&clean.stdout));
    let damaged = tmp.path().join("damaged");
    std::fs::create_dir_all(&damaged).expect("mkdir");
    let mut segments: Vec<_> = std::fs::read_dir(&dir).expect("ls").map(|e| e.expect("e").path()).collect();
    segments.sort();
    for p in &segments {
        std::fs::copy(p, damaged.join(p.file_name().expect("name"))).expect("copy");
    }
    let first = damaged.join(segments[0].file_name().expect("name"));
    let mut bytes = std::fs::read(&first).expect("read");
    let log = vlngpt_replay::inspect::read_log(&dir).expect("read log");
    let item_offset = log.entries[0].offset.expect("offset");
    bytes[item_offset as usize + 20] ^= 0xff;
    bytes.extend_from_slice(b"VLNR\x01\xff\xff");
    std::fs::write(&first, &bytes).expect("write");
    let before = file_digests(&damaged);
    let out = vlngpt(&["replay", "verify", "--dir", damaged.to_str().expect("utf8")]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.contains("DAMAGED"), "{text}");
    assert!(text.contains(&format!("at byte {item_offset}: checksum mismatch")), "{text}");
    assert_eq!(file_digests(&damaged), before, "verify modified nothing");
}

/// A trajectory that is small compressed and large decoded: `steps` steps of 64 candidates
/// with 118-byte viewpoint ids (3 KB compressed, 8 MB decoded at 1,024 steps).
fn bulky_request(sequence: u64, steps: usize) -> vlngpt_proto::pb::InsertRequest {
    let mut r = synthetic_record("actor-bulk", sequence, 1 + sequence % 5, steps);
    let id = |j: usize| format!("{:x<118}", format!("viewpoint-{j:03}-"));
    for s in &mut r.steps {
        s.viewpoint = id(999);
        s.candidates = (0..64).map(id).collect();
        s.action = 1;
    }
    vlngpt_proto::pb::InsertRequest {
        schema_version: vlngpt_proto::SCHEMA_VERSION,
        actor_id: r.actor_id.clone(),
        sequence,
        trajectory: vlngpt_proto::codec::encode_trajectory(&r).into(),
        retry: false,
    }
}

/// Writes a shard directory of `n` [`bulky_request`]s through a shard's own store.
fn write_bulky_shard(dir: &std::path::Path, n: u64, steps: usize, segment_bytes: u64) {
    use prost::Message;
    use vlngpt_replay::config::ShardConfig;
    use vlngpt_replay::store::{InsertOutcome, Item, Store};
    let config = ShardConfig {
        dir: Some(dir.to_path_buf()),
        capacity_bytes: 1 << 40,
        max_trajectory_bytes: 64 << 20,
        segment_bytes,
        ..ShardConfig::default()
    };
    let (mut store, _) = Store::open(config).expect("open");
    for seq in 1..=n {
        let req = bulky_request(seq, steps);
        let item = Item::from_insert(&req).expect("valid");
        let bytes: bytes::Bytes = req.encode_to_vec().into();
        assert_eq!(store.insert_batch(vec![(item, bytes)]).expect("insert"), vec![InsertOutcome::Stored]);
    }
}

/// The offline commands stream the log (one decoded trajectory at a time): on trajectories
/// that are small compressed and large decoded they print what the live reader would, and
/// stop early where they can.
#[test]
fn offline_commands_stream_bulky_trajectories() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("segments");
    write_bulky_shard(&dir, 6, 256, 4096);
    let d = dir.to_str().expect("utf8");
    assert!(std::fs::read_dir(&dir).expect("ls").count() >= 2, "several segments");
    let ls = ok(&["replay", "ls", "--dir", d]);
    assert!(ls.starts_with("id ") && ls.ends_with("\n6 trajectories\n"), "{ls}");
    let limited = ok(&["replay", "ls", "--dir", d, "--limit", "2"]);
    assert!(limited.contains("actor-bulk:2 ") && !limited.contains("actor-bulk:3 "), "{limited}");
    assert!(limited.ends_with("\n2 trajectories\n"), "{limited}");
    let none = ok(&["replay", "ls", "--dir", d, "--min-version", "99"]);
    assert_eq!(none.lines().count(), 2, "the header and the count:\n{none}");
    let show = ok(&["replay", "show", "actor-bulk:5", "--dir", d]);
    assert!(show.starts_with("trajectory actor-bulk:5 "), "{show}");
    assert!(show.contains(&format!("candidates: STOP, {:x<118}", "viewpoint-000-")), "{show}");
    let dump = ok(&["replay", "dump", "--dir", d, "--max-version", "4"]);
    let rows: Vec<serde_json::Value> = dump.lines().map(|l| serde_json::from_str(l).expect("json")).collect();
    // versions 1 + seq % 5: sequences 1..=6 have versions 2, 3, 4, 5, 1, 2
    let seqs: Vec<u64> = rows.iter().map(|r| r["sequence"].as_u64().expect("seq")).collect();
    assert_eq!(seqs, [1, 2, 3, 5, 6]);
    for r in &rows {
        assert_eq!(r["steps"].as_array().expect("steps").len(), 256);
        assert_eq!(r["policy_lag"].as_u64(), Some(4 - r["policy_version"].as_u64().expect("version")));
    }
    let png = tmp.path().join("stats.png");
    let stats = ok(&["replay", "stats", "--dir", d, "--out", png.to_str().expect("utf8")]);
    assert!(stats.contains("6 trajectories") && stats.contains("steps               1536"), "{stats}");
    let info = ok(&["replay", "info", "--dir", d]);
    assert!(info.contains("trajectories        6 (0 demonstrations, 3 successes)"), "{info}");
    let verify = ok(&["replay", "verify", "--dir", d]);
    assert!(verify.contains("6 trajectories, 0 duplicate records, 0 problem(s)"), "{verify}");
}

/// Writes the shard of the memory measurement: 100 trajectories of 1,024 steps × 64
/// candidates with 118-byte ids (3 KB compressed, 8 MB decoded each) into
/// `$VLNGPT_BULKY_SHARD`. Measure by hand, e.g.
/// `VLNGPT_BULKY_SHARD=/tmp/bulky cargo test -p vlngpt --test replay_inspect -- --ignored bulky`
/// then `/usr/bin/time -v vlngpt replay dump --dir /tmp/bulky > /dev/null` (its maximum
/// resident set size); the offline commands hold one decoded trajectory at a time (a few
/// more decoded ahead, one per core up to `vlngpt_replay::recovery::DECODE_AHEAD`), not
/// the log.
#[test]
#[ignore = "writes the shard of a by-hand memory measurement"]
fn bulky_shard_for_memory_measurement() {
    use vlngpt_replay::config::ShardConfig;
    let Some(dir) = std::env::var_os("VLNGPT_BULKY_SHARD") else {
        eprintln!("set VLNGPT_BULKY_SHARD to the directory to write");
        return;
    };
    write_bulky_shard(std::path::Path::new(&dir), 100, 1024, ShardConfig::default().segment_bytes);
}

/// Peak resident memory of this process so far, in MiB (Linux).
fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kib = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok());
    kib.unwrap_or(0.0) / 1024.0
}

/// By hand, on the shard [`bulky_shard_for_memory_measurement`] writes: the peak memory
/// of streaming it ([`vlngpt_replay::inspect::visit_log`], what the offline commands do)
/// against reading it whole ([`vlngpt_replay::inspect::read_log`], what they did), in
/// one process, streaming first (the peak only grows).
#[test]
#[ignore = "a by-hand memory measurement"]
fn bulky_shard_peak_memory() {
    let Some(dir) = std::env::var_os("VLNGPT_BULKY_SHARD") else {
        eprintln!("set VLNGPT_BULKY_SHARD to a directory bulky_shard_for_memory_measurement wrote");
        return;
    };
    let dir = std::path::Path::new(&dir);
    let before = peak_rss_mib();
    let mut n = 0;
    let filter = vlngpt_replay::inspect::Filter::default();
    vlngpt_replay::inspect::visit_log(dir, &filter, |e| {
        n += e.record.steps.len();
        Ok::<_, vlngpt_replay::Error>(std::ops::ControlFlow::Continue(()))
    })
    .expect("stream");
    let streamed = peak_rss_mib();
    let whole = vlngpt_replay::inspect::read_log(dir).expect("read");
    let held = peak_rss_mib();
    println!(
        "peak RSS: {before:.0} MiB at start, {streamed:.0} MiB after streaming {n} steps, {held:.0} MiB after reading {} trajectories whole",
        whole.entries.len()
    );
}
