//! The embedded environment: deterministic, R2R-shaped episodes, unseen houses kept out of
//! train, written in R2R's layout so `data check` and every R2R reader accept it, views
//! that carry what instructions refer to, and goals that the start alone does not give away.

use std::collections::BTreeSet;
use std::sync::OnceLock;

use vlngpt_common::check::check_data_dir;
use vlngpt_common::dataset::NavData;
use vlngpt_common::embedded::layout::Place;
use vlngpt_common::embedded::vision::Codebook;
use vlngpt_common::embedded::{goal_diversity, EmbeddedConfig, EmbeddedEnv};

fn env() -> &'static EmbeddedEnv {
    static ENV: OnceLock<EmbeddedEnv> = OnceLock::new();
    ENV.get_or_init(|| EmbeddedEnv::generate(&EmbeddedConfig::default()).expect("generates"))
}

#[test]
fn generation_is_deterministic_and_seed_dependent() {
    let a = EmbeddedEnv::generate(&EmbeddedConfig { train_houses: 2, unseen_houses: 1, ..EmbeddedConfig::default() })
        .expect("a");
    let b = EmbeddedEnv::generate(&EmbeddedConfig { train_houses: 2, unseen_houses: 1, ..EmbeddedConfig::default() })
        .expect("b");
    assert_eq!(a.splits, b.splits);
    assert_eq!(a.connectivity(), b.connectivity());
    let c = EmbeddedEnv::generate(&EmbeddedConfig {
        seed: 99,
        train_houses: 2,
        unseen_houses: 1,
        ..EmbeddedConfig::default()
    })
    .expect("c");
    assert_ne!(a.splits["train"][0].path, c.splits["train"][0].path);
}

#[test]
fn fewer_train_instructions_leave_the_validation_splits_as_they_are() {
    let small = EmbeddedConfig { train_houses: 3, unseen_houses: 1, ..EmbeddedConfig::default() };
    let all = EmbeddedEnv::generate(&small).expect("all");
    let one = EmbeddedEnv::generate(&EmbeddedConfig { train_instructions_per_path: 1, ..small.clone() }).expect("one");
    assert_eq!(all.splits["val_seen"], one.splits["val_seen"]);
    assert_eq!(all.splits["val_unseen"], one.splits["val_unseen"]);
    assert_eq!(all.splits["train"].len(), one.splits["train"].len());
    for (a, b) in all.splits["train"].iter().zip(&one.splits["train"]) {
        assert_eq!((a.path_id, &a.path), (b.path_id, &b.path));
        assert_eq!(a.instructions.len(), 3);
        assert_eq!(b.instructions, a.instructions[..1]);
    }
    // a cap above what is generated keeps them all
    let capped = EmbeddedEnv::generate(&EmbeddedConfig { train_instructions_per_path: 4, ..small }).expect("capped");
    assert_eq!(capped.splits, all.splits);
}

#[test]
fn episodes_are_shaped_like_r2r() {
    let env = env();
    let world = env.world().expect("world");
    for (split, paths) in &env.splits {
        assert!(paths.len() >= 100, "{split}: {} paths", paths.len());
        let mut lengths = Vec::new();
        for p in paths {
            assert!((4..=7).contains(&p.path.len()), "{split} path {} has {} viewpoints", p.path_id, p.path.len());
            let scene = world.scene(&p.scan).expect("scan");
            let nodes = scene.nodes(&p.path).expect("nodes");
            let length = scene.paths.path_length(&nodes);
            assert!((5.0..=20.0).contains(&length), "{split} path {}: {length} m", p.path_id);
            assert!((length - p.distance.expect("distance")).abs() < 0.006);
            assert_eq!(p.instructions.len(), 3);
            lengths.push(length);
        }
        let mean = lengths.iter().sum::<f64>() / lengths.len() as f64;
        assert!((7.0..=13.0).contains(&mean), "{split}: mean length {mean}");
    }
    // edges are 1.5-3.2 m on average
    let mut edge_lengths = Vec::new();
    for scene in world.scenes() {
        for node in 0..scene.graph.len() as u32 {
            edge_lengths.extend(scene.graph.edges(node).map(|(_, w)| w));
        }
    }
    let mean_edge = edge_lengths.iter().sum::<f64>() / edge_lengths.len() as f64;
    assert!((1.5..=3.0).contains(&mean_edge), "mean edge {mean_edge}");
    assert!(edge_lengths.iter().all(|&w| w <= 3.6), "max edge {:?}", edge_lengths.iter().cloned().fold(0.0, f64::max));
}

#[test]
fn unseen_houses_never_appear_in_train() {
    let env = env();
    let scans = |split: &str| env.splits[split].iter().map(|p| p.scan.clone()).collect::<BTreeSet<_>>();
    let train = scans("train");
    assert!(train.is_disjoint(&scans("val_unseen")));
    assert!(scans("val_seen").is_subset(&train));
    assert_eq!(train.len(), EmbeddedConfig::default().train_houses);
    // val_seen reuses train starts but never a train (start, goal) pair
    let pairs = |split: &str| {
        env.splits[split].iter().map(|p| (p.path[0].clone(), p.path[p.path.len() - 1].clone())).collect::<BTreeSet<_>>()
    };
    assert!(pairs("train").is_disjoint(&pairs("val_seen")));
}

#[test]
fn goals_are_not_guessable_from_the_start() {
    let env = env();
    let world = env.world().expect("world");
    let stats = goal_diversity(&world, &env.splits["train"], &env.splits["val_seen"]).expect("stats");
    assert!(stats.mean_goals_per_start >= 3.0, "{stats:?}");
    assert!(stats.starts_with_several_goals >= 90.0, "{stats:?}");
    // walking to the start's most frequent train goal rarely succeeds on val_seen
    assert!(stats.start_only_guess_sr < 35.0, "{stats:?}");
    assert!(stats.guess_paths == env.splits["val_seen"].len());
}

#[test]
fn instructions_name_rooms_and_the_goal_landmark() {
    let env = env();
    let mut distinct = BTreeSet::new();
    for p in &env.splits["train"] {
        let house = env.houses.iter().find(|h| h.scan == p.scan).expect("house");
        let goal = house.viewpoints.iter().position(|v| v.id == p.path[p.path.len() - 1]).expect("goal");
        let room = house.room_of(goal);
        let landmarks: Vec<&str> = house.objects.iter().filter(|o| o.room == room).map(|o| o.name).collect();
        for text in &p.instructions {
            distinct.insert(text.clone());
            assert!(landmarks.iter().any(|l| text.contains(l)) || text.contains(house.rooms[room].name()), "{text}");
        }
    }
    let total: usize = env.splits["train"].iter().map(|p| p.instructions.len()).sum();
    assert!(distinct.len() as f64 > 0.9 * total as f64, "{} distinct of {total}", distinct.len());
}

#[test]
fn view_features_carry_the_room_and_objects_in_view() {
    let env = env();
    let codebook = Codebook::new(env.config.feature_dim);
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let mut own_room = 0usize;
    let mut other_room = 0usize;
    let mut varying = 0usize;
    let mut total = 0usize;
    for house in &env.houses {
        for vp in &house.viewpoints {
            let Place::Room(room) = vp.place else { continue };
            let f = env.features.get(&house.scan, &vp.id).expect("in memory").expect("features for every viewpoint");
            let d = env.config.feature_dim;
            // averaged over the panorama, the own room is what the views see most
            let mean: Vec<f32> = (0..d).map(|k| (0..36).map(|view| f[view * d + k]).sum::<f32>() / 36.0).collect();
            let down = &mean[..];
            let own = dot(down, codebook.room(house.rooms[room].kind));
            let best_other = house
                .rooms
                .iter()
                .filter(|r| r.kind != house.rooms[room].kind)
                .map(|r| dot(down, codebook.room(r.kind)))
                .fold(f32::MIN, f32::max);
            if own > best_other {
                own_room += 1;
            } else {
                other_room += 1;
            }
            // the 12 level views are not all alike
            let level: Vec<&[f32]> = (12..24).map(|k| &f[k * d..(k + 1) * d]).collect();
            let spread = level.iter().map(|x| dot(x, x)).fold(0.0f32, f32::max)
                - level.iter().map(|x| dot(x, x)).fold(f32::MAX, f32::min);
            if spread > 0.05 {
                varying += 1;
            }
            total += 1;
        }
    }
    assert!(own_room as f64 > 0.95 * (own_room + other_room) as f64, "{own_room} vs {other_room}");
    assert!(varying as f64 > 0.9 * total as f64, "{varying} of {total}");
}

#[test]
fn written_environment_reads_back_and_passes_the_data_check() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = EmbeddedConfig { train_houses: 4, unseen_houses: 2, feature_dim: 16, ..EmbeddedConfig::default() };
    let env = EmbeddedEnv::generate(&config).expect("generates");
    env.write(dir.path()).expect("writes");
    for f in [
        "connectivity/scans.txt",
        "tasks/R2R_train.json",
        "tasks/R2R_val_seen.json",
        "tasks/R2R_val_unseen.json",
        "features/views.safetensors",
        "embedded.json",
    ] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
    let report = check_data_dir(dir.path());
    assert!(report.ok(), "{:?}", report.problems);
    assert_eq!(report.scans, 6);
    assert_eq!(report.features.as_ref().map(|f| f.1), Some(16));
    let from_disk = NavData::load_dir(dir.path()).expect("loads as R2R");
    let in_memory = NavData::from_embedded(&env).expect("in memory");
    assert_eq!(from_disk.splits, in_memory.splits);
    let disk_features = from_disk.features.as_ref().expect("features");
    let (scan, vp) = &disk_features.keys()[0];
    assert_eq!(disk_features.get(scan, vp).expect("read"), env.features.get(scan, vp).expect("in memory"));
    assert_eq!(
        from_disk.episodes("val_unseen").expect("episodes").len(),
        in_memory.episodes("val_unseen").expect("episodes").len()
    );
}

/// The instructions of the default environment identify their goals: a privileged agent
/// that reads the generator's structured description (turn sides, rooms left, crossed and
/// entered, the goal's landmark) and picks uniformly among the goals consistent with it
/// succeeds at least 95 % of the time, so the task's ceiling is not the generator's.
#[test]
fn instructions_identify_their_goals() {
    let env = vlngpt_common::embedded::EmbeddedEnv::generate(&vlngpt_common::embedded::EmbeddedConfig::default())
        .expect("generates");
    for split in ["val_seen", "val_unseen"] {
        let c = env.instruction_ceiling(split).expect("ceiling");
        eprintln!("{split}: {c:?}");
        assert!(c.paths > 100, "{split}: {c:?}");
        assert!(c.privileged_sr >= 95.0, "{split}: instructions leave goals ambiguous: {c:?}");
        assert!(c.mean_consistent_goals >= 1.0, "{split}: the true goal is always consistent: {c:?}");
    }
}
