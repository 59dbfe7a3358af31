//! Feature files built from the real R2R annotations (REVERIE boxes, BLIP-2 captions,
//! geometry), checked against values computed here from the raw annotation lines.

use std::collections::HashSet;
use std::io::BufRead;

use vlngpt_common::geometry::NUM_VIEWS;
use vlngpt_common::scene::World;
use vlngpt_policy::semantic_features::{
    ahead_views, build_features, caption_sector, BoxWeight, FeatureSource, ObjectWeights, AHEAD_WEIGHT, GEOMETRY_DIM,
    ROOM_KINDS, ROOM_TEMPERATURE, VISIBLE_RANGE,
};
use vlngpt_policy::text::hash::HashEncoder;
use vlngpt_policy::text::TextEncoder;
use vlngpt_tests::r2r_dir;

const SCAN: &str = "17DRP5sb8fy";

fn first_line(path: &std::path::Path) -> serde_json::Value {
    let file = std::fs::File::open(path).expect("annotation file");
    let reader = std::io::BufReader::new(zstd::stream::read::Decoder::new(file).expect("zstd"));
    for line in reader.lines() {
        let v: serde_json::Value = serde_json::from_str(&line.expect("line")).expect("json");
        if v["scan"] == SCAN {
            return v;
        }
    }
    panic!("no line for {SCAN}");
}

#[test]
fn objects_captions_and_geometry_features() {
    let Some(dir) = r2r_dir() else { return };
    let world = World::load_scans(&dir, &[SCAN.to_string()]).expect("scan loads");
    let scans: HashSet<String> = [SCAN.to_string()].into_iter().collect();
    let encoder = HashEncoder::new(16);
    let n = world.scene(SCAN).expect("scene").graph.len();

    let objects = build_features(
        &dir,
        &world,
        FeatureSource::Objects,
        ObjectWeights::default(),
        Some(&encoder),
        Some(&scans),
        false,
    )
    .expect("objects");
    assert_eq!((objects.len(), objects.dim()), (n, 16));
    let line = first_line(&dir.join("semantics/reverie_bbox.jsonl.zst"));
    let vp = line["viewpoint"].as_str().expect("viewpoint");
    let mut expected = vec![0f32; NUM_VIEWS * 16];
    for o in line["objects"].as_object().expect("objects").values() {
        let v = encoder.embed_one(&o["name"].as_str().expect("name").replace('#', " "));
        for (view, b) in o["visible_pos"].as_array().expect("views").iter().zip(o["bbox2d"].as_array().expect("boxes"))
        {
            let view = view.as_u64().expect("view") as usize;
            let area = (b[2].as_f64().expect("w") * b[3].as_f64().expect("h") / (640.0 * 480.0)) as f32;
            for k in 0..16 {
                expected[view * 16 + k] += area * v[k];
            }
        }
    }
    let got = objects.get(SCAN, vp).expect("read").expect("viewpoint present");
    let worst = got.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(worst < 1e-5, "objects feature differs by {worst}");
    assert!(expected.iter().any(|&x| x != 0.0));

    let captions = build_features(
        &dir,
        &world,
        FeatureSource::Captions,
        ObjectWeights::default(),
        Some(&encoder),
        Some(&scans),
        false,
    )
    .expect("captions");
    let line = first_line(&dir.join("semantics/navgpt_captions.jsonl.zst"));
    let vp = line["viewpoint"].as_str().expect("viewpoint");
    let got = captions.get(SCAN, vp).expect("read").expect("present");
    for view in [0usize, 13, 35] {
        // view 13: heading 30 deg -> sector 0, middle; view 35: heading 330 -> sector 7, top
        let caption = line["sectors"][caption_sector(view)][view / 12].as_str().expect("caption");
        assert_eq!(&got[view * 16..(view + 1) * 16], encoder.embed_one(caption).as_slice(), "view {view}");
    }
    assert_eq!((caption_sector(13), caption_sector(35), caption_sector(2)), (0, 7, 1));

    let geometry =
        build_features(&dir, &world, FeatureSource::Geometry, ObjectWeights::default(), None, Some(&scans), false)
            .expect("geometry");
    assert_eq!(geometry.dim(), GEOMETRY_DIM);
    let scene = world.scene(SCAN).expect("scene");
    for node in 0..scene.graph.len() as u32 {
        let f = geometry.get(SCAN, scene.graph.id(node)).expect("read").expect("present");
        let seen: f32 = (0..NUM_VIEWS).map(|v| f[v * GEOMETRY_DIM + 1]).sum();
        assert_eq!(seen as usize, scene.candidates_at(node).len());
    }
}

/// `source` built over the test scan, with 16-wide hash vectors of the names.
fn scan_features(dir: &std::path::Path, world: &World, source: FeatureSource) -> vlngpt_common::features::FeatureStore {
    weighted_scan_features(dir, world, source, ObjectWeights::default())
}

fn weighted_scan_features(
    dir: &std::path::Path,
    world: &World,
    source: FeatureSource,
    weights: ObjectWeights,
) -> vlngpt_common::features::FeatureStore {
    let scans: HashSet<String> = [SCAN.to_string()].into_iter().collect();
    build_features(dir, world, source, weights, Some(&HashEncoder::new(16)), Some(&scans), false)
        .expect("features build")
}

#[test]
fn object_weights_change_the_sums_and_the_files_identity() {
    let Some(dir) = r2r_dir() else { return };
    let world = World::load_scans(&dir, &[SCAN.to_string()]).expect("scan loads");
    let d = 16;
    let encoder = HashEncoder::new(d);
    let presence = ObjectWeights { boxes: BoxWeight::Presence, ..ObjectWeights::default() };
    let objects = weighted_scan_features(&dir, &world, FeatureSource::Objects, presence);
    // every box counts 1: the view's sum of the names seen in it
    let line = first_line(&dir.join("semantics/reverie_bbox.jsonl.zst"));
    let mut expected = vec![0f32; NUM_VIEWS * d];
    for o in line["objects"].as_object().expect("objects").values() {
        let v = encoder.embed_one(&o["name"].as_str().expect("name").replace('#', " "));
        for view in o["visible_pos"].as_array().expect("views") {
            let view = view.as_u64().expect("view") as usize;
            for k in 0..d {
                expected[view * d + k] += v[k];
            }
        }
    }
    let got = objects.get(SCAN, line["viewpoint"].as_str().expect("viewpoint")).expect("read").expect("present");
    let worst = got.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(worst < 1e-5, "presence-weighted objects differ by {worst}");
    // the neighbours' weight scales what they add: own + w·(what the default adds)/AHEAD_WEIGHT
    let own = scan_features(&dir, &world, FeatureSource::Objects);
    let default = scan_features(&dir, &world, FeatureSource::ObjectsAhead);
    let double = ObjectWeights { ahead: 2.0 * AHEAD_WEIGHT, ..ObjectWeights::default() };
    let heavier = weighted_scan_features(&dir, &world, FeatureSource::ObjectsAhead, double);
    let scene = world.scene(SCAN).expect("scene");
    for node in 0..scene.graph.len() as u32 {
        let id = scene.graph.id(node);
        let (a, b, c) = (
            own.get(SCAN, id).expect("read").expect("present").into_owned(),
            default.get(SCAN, id).expect("read").expect("present").into_owned(),
            heavier.get(SCAN, id).expect("read").expect("present").into_owned(),
        );
        for k in 0..a.len() {
            assert!((c[k] - (a[k] + 2.0 * (b[k] - a[k]))).abs() < 1e-4, "node {node} value {k}");
        }
    }
    // the defaults keep the identity files had before the settings existed; others name them
    let source = |s: &vlngpt_common::features::FeatureStore| s.metadata()["source"].clone();
    assert_eq!(source(&default), format!("reverie-objects-ahead {}", encoder.identity()));
    assert_eq!(source(&heavier), format!("reverie-objects-ahead {} ahead=1", encoder.identity()));
    // two hops: own objects plus, in the view of each neighbour, the weight times what the
    // neighbour's own objects-ahead row holds looking the same way
    let two = weighted_scan_features(
        &dir,
        &world,
        FeatureSource::ObjectsAhead,
        ObjectWeights { hops: 2, ..ObjectWeights::default() },
    );
    assert_eq!(source(&two), format!("reverie-objects-ahead {} hops=2", encoder.identity()));
    let mut deeper = 0;
    for node in 0..scene.graph.len() as u32 {
        let id = scene.graph.id(node);
        let expected = ahead_of(scene, node, own.get(SCAN, id).expect("read").expect("present").into_owned(), &default);
        let got = two.get(SCAN, id).expect("read").expect("present").into_owned();
        let worst = got.iter().zip(&expected).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(worst < 1e-5, "node {node}: two hops differ by {worst}");
        deeper += usize::from(got != default.get(SCAN, id).expect("read").expect("present").into_owned());
    }
    assert!(deeper > scene.graph.len() / 2, "only {deeper} viewpoints see farther with two hops");
    assert_eq!(source(&objects), format!("reverie-objects {} boxes=presence", encoder.identity()));
    assert_eq!("presence".parse::<BoxWeight>(), Ok(BoxWeight::Presence));
    assert!("count".parse::<BoxWeight>().is_err());
}

/// `base` (a viewpoint's own row) plus, in the view of each navigable neighbour of `node`,
/// AHEAD_WEIGHT / 3 times the neighbour's row of `rows` in the views looking the same way:
/// objects-ahead computed from the raw rows.
fn ahead_of(
    scene: &vlngpt_common::scene::Scene,
    node: u32,
    mut base: Vec<f32>,
    rows: &vlngpt_common::features::FeatureStore,
) -> Vec<f32> {
    let d = base.len() / NUM_VIEWS;
    for c in scene.candidates_at(node) {
        let b = rows.get(SCAN, scene.graph.id(c.viewpoint)).expect("read").expect("neighbour present").into_owned();
        let view = c.view_index as usize;
        for vb in ahead_views(view) {
            for k in 0..d {
                base[view * d + k] += AHEAD_WEIGHT / 3.0 * b[vb * d + k];
            }
        }
    }
    base
}

#[test]
fn objects_ahead_adds_each_neighbours_objects_to_the_view_that_sees_it() {
    let Some(dir) = r2r_dir() else { return };
    let world = World::load_scans(&dir, &[SCAN.to_string()]).expect("scan loads");
    let d = 16;
    let own = scan_features(&dir, &world, FeatureSource::Objects);
    let ahead = scan_features(&dir, &world, FeatureSource::ObjectsAhead);
    assert_eq!((ahead.len(), ahead.dim()), (own.len(), d));
    let scene = world.scene(SCAN).expect("scene");
    let mut changed = 0;
    for node in 0..scene.graph.len() as u32 {
        let a = own.get(SCAN, scene.graph.id(node)).expect("read").expect("present").into_owned();
        let expected = ahead_of(scene, node, a.clone(), &own);
        let got = ahead.get(SCAN, scene.graph.id(node)).expect("read").expect("present").into_owned();
        let worst = got.iter().zip(&expected).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(worst < 1e-5, "node {node}: objects-ahead differs by {worst}");
        // views that see no neighbour keep their own objects exactly
        for view in 0..NUM_VIEWS {
            if scene.candidates_at(node).iter().all(|c| c.view_index as usize != view) {
                assert_eq!(&got[view * d..(view + 1) * d], &a[view * d..(view + 1) * d]);
            }
        }
        changed += usize::from(got != a);
    }
    assert!(changed > scene.graph.len() / 2, "only {changed} viewpoints gained anything from their neighbours");
    assert_eq!(ahead_views(13).collect::<Vec<_>>(), vec![0, 1, 2, 12, 13, 14, 24, 25, 26]);
    assert_eq!(ahead_views(0).collect::<Vec<_>>(), vec![11, 0, 1, 23, 12, 13, 35, 24, 25]);
}

/// The room vector of every annotated viewpoint of the test scan, computed here in f64 from
/// the raw annotation lines: the mean of its distinct names' vectors scored against each
/// room kind's vector by cosine, the kinds mixed by the softmax of the scores over the
/// temperature.
fn room_vectors(dir: &std::path::Path, encoder: &HashEncoder) -> std::collections::HashMap<String, Vec<f64>> {
    let file = std::fs::File::open(dir.join("semantics/reverie_bbox.jsonl.zst")).expect("annotation file");
    let reader = std::io::BufReader::new(zstd::stream::read::Decoder::new(file).expect("zstd"));
    let kinds: Vec<Vec<f64>> =
        ROOM_KINDS.iter().map(|k| encoder.embed_one(k).iter().map(|&x| f64::from(x)).collect()).collect();
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let mut out = std::collections::HashMap::new();
    for line in reader.lines() {
        let v: serde_json::Value = serde_json::from_str(&line.expect("line")).expect("json");
        if v["scan"] != SCAN {
            continue;
        }
        let names: std::collections::BTreeSet<String> = v["objects"]
            .as_object()
            .expect("objects")
            .values()
            .map(|o| o["name"].as_str().expect("name").replace('#', " "))
            .collect();
        if names.is_empty() {
            continue;
        }
        let mut mean = vec![0f64; kinds[0].len()];
        for n in &names {
            for (m, x) in mean.iter_mut().zip(encoder.embed_one(n)) {
                *m += f64::from(x) / names.len() as f64;
            }
        }
        let scores: Vec<f64> = kinds
            .iter()
            .map(|k| {
                k.iter().zip(&mean).map(|(a, b)| a * b).sum::<f64>()
                    / (norm(k) * norm(&mean))
                    / f64::from(ROOM_TEMPERATURE)
            })
            .collect();
        let total: f64 = scores.iter().map(|s| s.exp()).sum();
        let mut room = vec![0f64; mean.len()];
        for (k, s) in kinds.iter().zip(&scores) {
            for (r, x) in room.iter_mut().zip(k) {
                *r += s.exp() / total * x;
            }
        }
        out.insert(v["viewpoint"].as_str().expect("viewpoint").to_string(), room);
    }
    out
}

#[test]
fn room_kinds_add_each_viewpoints_room_to_its_views_and_the_neighbours_to_the_view_that_sees_it() {
    let Some(dir) = r2r_dir() else { return };
    let world = World::load_scans(&dir, &[SCAN.to_string()]).expect("scan loads");
    let d = 16;
    let encoder = HashEncoder::new(d);
    let weight = 0.2f32;
    let plain = scan_features(&dir, &world, FeatureSource::ObjectsAhead);
    let with_rooms = weighted_scan_features(
        &dir,
        &world,
        FeatureSource::ObjectsAhead,
        ObjectWeights { rooms: weight, ..ObjectWeights::default() },
    );
    assert_eq!(with_rooms.metadata()["source"], format!("reverie-objects-ahead {} rooms=0.2", encoder.identity()));
    let rooms = room_vectors(&dir, &encoder);
    let scene = world.scene(SCAN).expect("scene");
    assert!(rooms.len() > scene.graph.len() / 2, "only {} viewpoints of the scan hold objects", rooms.len());
    let (mut own_added, mut neighbours_added) = (0, 0);
    for node in 0..scene.graph.len() as u32 {
        let id = scene.graph.id(node);
        let mut expected: Vec<f64> =
            plain.get(SCAN, id).expect("read").expect("present").iter().map(|&x| f64::from(x)).collect();
        if let Some(own) = rooms.get(id) {
            own_added += 1;
            for view in expected.chunks_exact_mut(d) {
                for (x, r) in view.iter_mut().zip(own) {
                    *x += f64::from(weight) * r;
                }
            }
        }
        for c in scene.candidates_at(node) {
            let Some(theirs) = rooms.get(scene.graph.id(c.viewpoint)) else { continue };
            neighbours_added += 1;
            let view = c.view_index as usize;
            for (x, r) in expected[view * d..(view + 1) * d].iter_mut().zip(theirs) {
                *x += f64::from(weight) * r;
            }
        }
        let got = with_rooms.get(SCAN, id).expect("read").expect("present").into_owned();
        let worst = got.iter().zip(&expected).map(|(x, y)| (f64::from(*x) - y).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-5, "node {node}: rooms differ by {worst}");
    }
    assert!(own_added > 0 && neighbours_added > own_added, "{own_added} own rooms, {neighbours_added} neighbours'");
}

#[test]
fn objects_visible_averages_what_each_viewpoint_in_line_of_sight_holds() {
    let Some(dir) = r2r_dir() else { return };
    let world = World::load_scans(&dir, &[SCAN.to_string()]).expect("scan loads");
    let d = 16;
    let own = scan_features(&dir, &world, FeatureSource::Objects);
    let visible = scan_features(&dir, &world, FeatureSource::ObjectsVisible);
    // the raw connectivity file: positions from the poses, line of sight from `visible`
    let raw: Vec<serde_json::Value> = serde_json::from_slice(
        &std::fs::read(dir.join(format!("connectivity/{SCAN}_connectivity.json"))).expect("connectivity"),
    )
    .expect("json");
    let position = |r: &serde_json::Value| {
        let p = |k: usize| r["pose"][k].as_f64().expect("pose");
        [p(3), p(7), p(11)]
    };
    let mut changed = 0;
    let mut checked = 0;
    for a in raw.iter().filter(|r| r["included"] == true) {
        let id_a = a["image_id"].as_str().expect("id");
        let from = position(a);
        let mut expected = own.get(SCAN, id_a).expect("read").expect("present").into_owned();
        let before = expected.clone();
        let mut sums = vec![0f32; NUM_VIEWS * d];
        let mut counts = [0u32; NUM_VIEWS];
        for (b, seen) in raw.iter().zip(a["visible"].as_array().expect("visible")) {
            let id_b = b["image_id"].as_str().expect("id");
            if seen != true || b["included"] != true || id_b == id_a {
                continue;
            }
            let to = position(b);
            let (dx, dy, dz) = (to[0] - from[0], to[1] - from[1], to[2] - from[2]);
            if (dx * dx + dy * dy + dz * dz).sqrt() > VISIBLE_RANGE {
                continue;
            }
            let heading = dx.atan2(dy).rem_euclid(std::f64::consts::TAU);
            let elevation = dz.atan2((dx * dx + dy * dy).sqrt());
            let view = vlngpt_common::geometry::closest_view(heading, elevation);
            let b_own = own.get(SCAN, id_b).expect("read").expect("present").into_owned();
            counts[view] += 1;
            for vb in ahead_views(view) {
                for k in 0..d {
                    sums[view * d + k] += b_own[vb * d + k] / 3.0;
                }
            }
        }
        for view in 0..NUM_VIEWS {
            if counts[view] > 0 {
                for k in 0..d {
                    expected[view * d + k] += AHEAD_WEIGHT * sums[view * d + k] / counts[view] as f32;
                }
            }
        }
        let got = visible.get(SCAN, id_a).expect("read").expect("present").into_owned();
        let worst = got.iter().zip(&expected).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(worst < 1e-5, "{id_a}: objects-visible differs by {worst}");
        changed += usize::from(got != before);
        checked += 1;
    }
    assert!(checked > 10 && changed > checked / 2, "{changed} of {checked} viewpoints gained anything");
}
