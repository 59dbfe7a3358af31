//! Observation features for R2R built from real annotations, since the Matterport
//! panoramas are licence-gated (see the R2R data README):
//! - `objects`: per view, the text embeddings of the REVERIE object names visible in it,
//!   each weighted by its box area over the 640x480 image area (or by 1, [`BoxWeight`]),
//!   summed;
//! - `objects-ahead`: `objects`, plus in the view of each navigable neighbour what that
//!   neighbour's `objects` show in the same direction (REVERIE keeps only objects within
//!   3 m of a viewpoint, so 71 % of the views hold none: the farther part of what a view
//!   sees is approximated from the viewpoint it leads to);
//! - `objects-visible`: the same with every viewpoint in line of sight within
//!   [`VISIBLE_RANGE`] (the connectivity files' `visible`), navigable or not, averaged per
//!   view;
//! - `captions`: per view, the text embedding of its BLIP-2 caption — the caption of the
//!   45-degree heading sector that contains the view's heading, at the view's elevation
//!   level (down / middle / top);
//! - `geometry`: navigability only — per view, whether a navigable neighbour is seen in it,
//!   how many, the inverse distance of the nearest, and their mean elevation.
//!
//! Names and captions are embedded once each (deduplicated) with any [`TextEncoder`].

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::io::BufRead;
use std::path::Path;

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::text::TextEncoder;
use vlngpt_common::features::FeatureStore;
use vlngpt_common::geometry::{closest_view, elevation_between, euclidean, heading_between, view_heading, NUM_VIEWS};
use vlngpt_common::progress::progress_bar;
use vlngpt_common::scene::World;

/// The annotation a feature file is built from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureSource {
    /// REVERIE object boxes.
    Objects,
    /// REVERIE object boxes, with the objects near each navigable neighbour added to the
    /// view it is seen in.
    ObjectsAhead,
    /// REVERIE object boxes, with the objects near each viewpoint in line of sight added
    /// to the view it is seen in.
    ObjectsVisible,
    /// BLIP-2 captions.
    Captions,
    /// Navigable-candidate geometry.
    Geometry,
}

impl FeatureSource {
    const ALL: [Self; 5] = [Self::Objects, Self::ObjectsAhead, Self::ObjectsVisible, Self::Captions, Self::Geometry];

    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Objects => "objects",
            Self::ObjectsAhead => "objects-ahead",
            Self::ObjectsVisible => "objects-visible",
            Self::Captions => "captions",
            Self::Geometry => "geometry",
        }
    }
}

impl std::fmt::Display for FeatureSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for FeatureSource {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match Self::ALL.into_iter().find(|f| f.name() == s) {
            Some(f) => Ok(f),
            None => Err(format!(
                "unknown feature source '{s}' (expected objects, objects-ahead, objects-visible, captions or geometry)"
            )),
        }
    }
}

/// Image area of a REVERIE box's view.
const IMAGE_AREA: f64 = 640.0 * 480.0;
/// Weight of a neighbour's objects in the view that sees it (`objects-ahead`): of the sum
/// of the neighbour's 9 views that look the same way (three headings, three elevations),
/// averaged over the elevations.
pub const AHEAD_WEIGHT: f32 = 0.5;

/// The kinds of room [`ObjectWeights::rooms`] reads from a viewpoint's objects: the region
/// categories of Matterport3D's house segmentations (its "other room", "junk" and "no
/// label" left out), in words an instruction would use.
pub const ROOM_KINDS: [&str; 27] = [
    "bathroom",
    "bedroom",
    "closet",
    "dining room",
    "entryway",
    "family room",
    "garage",
    "hallway",
    "library",
    "laundry room",
    "kitchen",
    "living room",
    "conference room",
    "lounge",
    "office",
    "porch",
    "game room",
    "stairs",
    "toilet",
    "utility room",
    "tv room",
    "gym",
    "garden",
    "balcony",
    "bar",
    "classroom",
    "spa",
];
/// Temperature of the softmax over [`ROOM_KINDS`] of the cosines between a viewpoint's
/// objects and each kind's text vector.
pub const ROOM_TEMPERATURE: f32 = 0.05;

/// What each object box of a view weighs in its sum (`objects` sources).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BoxWeight {
    /// Its area over the image's: large objects dominate a view.
    #[default]
    Area,
    /// 1: every object seen counts the same, however small its box.
    Presence,
}

impl BoxWeight {
    /// Its name on the command line and in a feature file's identity.
    pub fn name(self) -> &'static str {
        match self {
            Self::Area => "area",
            Self::Presence => "presence",
        }
    }
}

impl std::str::FromStr for BoxWeight {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        [Self::Area, Self::Presence]
            .into_iter()
            .find(|w| w.name() == s)
            .ok_or_else(|| format!("unknown box weight '{s}' (expected area or presence)"))
    }
}

impl std::fmt::Display for BoxWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How the `objects` sources weigh what they sum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectWeights {
    /// Each box of a view.
    pub boxes: BoxWeight,
    /// What the neighbours hold (`objects-ahead`, `objects-visible`; [`AHEAD_WEIGHT`] by
    /// default).
    pub ahead: f32,
    /// How far ahead `objects-ahead` looks along the navigation graph: 1 (the default) adds
    /// what each navigable neighbour holds; 2 adds to it what the neighbours' own
    /// `objects-ahead` rows hold (their neighbours, weighted once more), and so on.
    pub hops: u32,
    /// Weight of the kinds of room read from the objects (`objects-ahead`; 0, the default,
    /// adds none): each annotated viewpoint's distinct object names, averaged, are scored
    /// against the text vectors of [`ROOM_KINDS`] (cosine, softmax at
    /// [`ROOM_TEMPERATURE`]) and the softmax-weighted mix of those vectors is its room
    /// vector; every view of a viewpoint adds `rooms` times its own, and the view of each
    /// navigable neighbour also that neighbour's.
    pub rooms: f32,
}

impl Default for ObjectWeights {
    fn default() -> Self {
        Self { boxes: BoxWeight::default(), ahead: AHEAD_WEIGHT, hops: 1, rooms: 0.0 }
    }
}

impl ObjectWeights {
    /// What the feature file's identity adds for settings other than the defaults (nothing
    /// for the defaults, so files built before these settings existed keep theirs).
    fn identity_suffix(&self) -> String {
        let default = Self::default();
        let mut out = String::new();
        if self.boxes != default.boxes {
            out.push_str(&format!(" boxes={}", self.boxes));
        }
        if self.ahead != default.ahead {
            out.push_str(&format!(" ahead={}", self.ahead));
        }
        if self.hops != default.hops {
            out.push_str(&format!(" hops={}", self.hops));
        }
        if self.rooms != default.rooms {
            out.push_str(&format!(" rooms={}", self.rooms));
        }
        out
    }
}

/// Farthest viewpoint in line of sight whose objects `objects-visible` adds (metres).
pub const VISIBLE_RANGE: f64 = 10.0;
/// Width of geometry features.
pub const GEOMETRY_DIM: usize = 4;

#[derive(Debug, Deserialize)]
struct ObjectEntry {
    name: String,
    visible_pos: Vec<usize>,
    bbox2d: Vec<[f64; 4]>,
}

#[derive(Debug, Deserialize)]
struct ObjectLine {
    scan: String,
    viewpoint: String,
    objects: BTreeMap<String, ObjectEntry>,
}

#[derive(Debug, Deserialize)]
struct CaptionLine {
    scan: String,
    viewpoint: String,
    sectors: Vec<[String; 3]>,
}

/// Reads a `.jsonl.zst` (or plain `.jsonl`) file into typed lines, keeping `scans` only
/// when given; errors name the file and line.
fn read_lines<T: serde::de::DeserializeOwned>(path: &Path, keep: impl Fn(&T) -> bool) -> Result<Vec<T>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let reader: Box<dyn BufRead> = if path.extension().is_some_and(|e| e == "zst") {
        Box::new(std::io::BufReader::new(zstd::stream::read::Decoder::new(file).map_err(|e| Error::io(path, e))?))
    } else {
        Box::new(std::io::BufReader::new(file))
    };
    let mut out = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        let line = line.map_err(|e| Error::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        let value: T = serde_json::from_str(&line).map_err(|e| Error::invalid(path, format!("line {}: {e}", i + 1)))?;
        if keep(&value) {
            out.push(value);
        }
    }
    Ok(out)
}

/// Embeds distinct texts in chunks, with progress.
fn embed_unique(
    encoder: &dyn TextEncoder,
    texts: HashSet<String>,
    progress: bool,
) -> Result<HashMap<String, Vec<f32>>> {
    // sorted, so that every build embeds the same batches and repeats bit for bit
    let mut texts: Vec<String> = texts.into_iter().collect();
    texts.sort_unstable();
    let b = progress_bar(texts.len() as u64, "embedding texts", "", progress);
    let mut out = HashMap::with_capacity(texts.len());
    for chunk in texts.chunks(256) {
        let refs: Vec<&str> = chunk.iter().map(String::as_str).collect();
        for (t, v) in chunk.iter().zip(encoder.embed(&refs)?) {
            out.insert(t.clone(), v);
        }
        b.inc(chunk.len() as u64);
    }
    b.finish_and_clear();
    Ok(out)
}

/// Builds a feature store for the viewpoints of `world` (restricted to `scans` if given)
/// from the R2R data directory's `semantics/` annotations; `weights` applies to the
/// `objects` sources (the neighbours' weight only to those that add them).
pub fn build_features(
    data_dir: &Path,
    world: &World,
    source: FeatureSource,
    weights: ObjectWeights,
    encoder: Option<&dyn TextEncoder>,
    scans: Option<&HashSet<String>>,
    progress: bool,
) -> Result<FeatureStore> {
    let wanted = |scan: &str| scans.is_none_or(|s| s.contains(scan)) && world.scene(scan).is_ok();
    let need_encoder = || encoder.ok_or_else(|| Error::invalid(data_dir, "this feature source needs a text encoder"));
    match source {
        FeatureSource::Objects | FeatureSource::ObjectsAhead | FeatureSource::ObjectsVisible => {
            let path = data_dir.join("semantics").join("reverie_bbox.jsonl.zst");
            let lines: Vec<ObjectLine> = read_lines(&path, |l: &ObjectLine| wanted(&l.scan))?;
            let encoder = need_encoder()?;
            let names: HashSet<String> =
                lines.iter().flat_map(|l| l.objects.values().map(|o| o.name.replace('#', " "))).collect();
            let vectors = embed_unique(encoder, names, progress)?;
            let d = encoder.dim();
            let mut store = FeatureStore::new(d);
            let name = match source {
                FeatureSource::Objects => "reverie-objects",
                FeatureSource::ObjectsAhead => "reverie-objects-ahead",
                FeatureSource::ObjectsVisible => "reverie-objects-visible",
                FeatureSource::Captions | FeatureSource::Geometry => unreachable!("an objects source"),
            };
            let weights = match source {
                FeatureSource::Objects => ObjectWeights { ahead: AHEAD_WEIGHT, hops: 1, rooms: 0.0, ..weights },
                FeatureSource::ObjectsVisible => ObjectWeights { hops: 1, rooms: 0.0, ..weights },
                _ => weights,
            };
            store.set_metadata("source", &format!("{name} {}{}", encoder.identity(), weights.identity_suffix()));
            let b = progress_bar(lines.len() as u64, "objects", "", progress);
            let mut own: Vec<Vec<f32>> = Vec::with_capacity(lines.len());
            for l in &lines {
                let mut f = vec![0f32; NUM_VIEWS * d];
                for (id, o) in &l.objects {
                    if o.visible_pos.len() != o.bbox2d.len() {
                        return Err(Error::invalid(
                            &path,
                            format!(
                                "{}_{} object {id}: {} views but {} boxes",
                                l.scan,
                                l.viewpoint,
                                o.visible_pos.len(),
                                o.bbox2d.len()
                            ),
                        ));
                    }
                    let v = &vectors[&o.name.replace('#', " ")];
                    for (&view, bbox) in o.visible_pos.iter().zip(&o.bbox2d) {
                        if view >= NUM_VIEWS {
                            return Err(Error::invalid(
                                &path,
                                format!("{}_{} object {id}: view {view} out of range", l.scan, l.viewpoint),
                            ));
                        }
                        let w = match weights.boxes {
                            BoxWeight::Area => (bbox[2] * bbox[3] / IMAGE_AREA) as f32,
                            BoxWeight::Presence => 1.0,
                        };
                        for (x, y) in f[view * d..(view + 1) * d].iter_mut().zip(v) {
                            *x += w * y;
                        }
                    }
                }
                own.push(f);
                b.inc(1);
            }
            b.finish_and_clear();
            match source {
                FeatureSource::Objects => {
                    for (l, f) in lines.iter().zip(own) {
                        store.insert(&l.scan, &l.viewpoint, &f)?;
                    }
                }
                FeatureSource::ObjectsAhead => {
                    // hop h: each viewpoint's own objects plus its neighbours' rows of hop h - 1
                    // (hop 0: their own objects)
                    if weights.hops == 0 {
                        return Err(Error::invalid(&path, "objects-ahead looks at least one hop ahead, not 0"));
                    }
                    if !(weights.rooms.is_finite() && weights.rooms >= 0.0) {
                        return Err(Error::invalid(
                            &path,
                            format!("the room weight must be a finite number >= 0, not {}", weights.rooms),
                        ));
                    }
                    // the hops before the last are kept in memory; the last goes to the store
                    let mut reach: Option<Vec<Vec<f32>>> = None;
                    for _ in 1..weights.hops {
                        let around = Around::new(&lines, reach.as_deref().unwrap_or(&own[..]), d, weights.ahead);
                        let next: Vec<Vec<f32>> =
                            (0..lines.len()).map(|i| around.ahead(world, i, &own[i])).collect::<Result<_>>()?;
                        reach = Some(next);
                    }
                    let around = Around::new(&lines, reach.as_deref().unwrap_or(&own[..]), d, weights.ahead);
                    let rooms = (weights.rooms > 0.0).then(|| room_vectors(&lines, &vectors, encoder)).transpose()?;
                    for (i, l) in lines.iter().enumerate() {
                        let mut row = around.ahead(world, i, &own[i])?;
                        if let Some(rooms) = &rooms {
                            around.add_rooms(world, i, rooms, weights.rooms, &mut row)?;
                        }
                        store.insert(&l.scan, &l.viewpoint, &row)?;
                    }
                }
                FeatureSource::ObjectsVisible => {
                    let around = Around::new(&lines, &own, d, weights.ahead);
                    let mut sight: HashMap<&str, SightLines> = HashMap::new();
                    for (i, l) in lines.iter().enumerate() {
                        if !sight.contains_key(l.scan.as_str()) {
                            sight.insert(l.scan.as_str(), SightLines::load(data_dir, &l.scan)?);
                        }
                        store.insert(&l.scan, &l.viewpoint, &around.visible(world, &sight[l.scan.as_str()], i)?)?;
                    }
                }
                FeatureSource::Captions | FeatureSource::Geometry => unreachable!("an objects source"),
            }
            Ok(store)
        }
        FeatureSource::Captions => {
            let path = data_dir.join("semantics").join("navgpt_captions.jsonl.zst");
            let lines: Vec<CaptionLine> = read_lines(&path, |l: &CaptionLine| wanted(&l.scan))?;
            let encoder = need_encoder()?;
            for l in &lines {
                if l.sectors.len() != 8 {
                    return Err(Error::invalid(
                        &path,
                        format!("{}_{}: {} sectors, expected 8", l.scan, l.viewpoint, l.sectors.len()),
                    ));
                }
            }
            let captions: HashSet<String> = lines.iter().flat_map(|l| l.sectors.iter().flatten().cloned()).collect();
            let vectors = embed_unique(encoder, captions, progress)?;
            let d = encoder.dim();
            let mut store = FeatureStore::new(d);
            store.set_metadata("source", &format!("navgpt-captions {}", encoder.identity()));
            for l in &lines {
                let mut f = vec![0f32; NUM_VIEWS * d];
                for view in 0..NUM_VIEWS {
                    let sector = caption_sector(view);
                    let level = view / 12;
                    f[view * d..(view + 1) * d].copy_from_slice(&vectors[&l.sectors[sector][level]]);
                }
                store.insert(&l.scan, &l.viewpoint, &f)?;
            }
            Ok(store)
        }
        FeatureSource::Geometry => {
            let mut store = FeatureStore::new(GEOMETRY_DIM);
            store.set_metadata("source", "geometry");
            for scene in world.scenes().filter(|s| wanted(s.scan())) {
                for node in 0..scene.graph.len() as u32 {
                    let mut f = vec![0f32; NUM_VIEWS * GEOMETRY_DIM];
                    for c in scene.candidates_at(node) {
                        let row = &mut f[c.view_index as usize * GEOMETRY_DIM..][..GEOMETRY_DIM];
                        row[0] = 1.0;
                        row[1] += 1.0;
                        row[2] = row[2].max((1.0 / c.distance.max(0.1)) as f32);
                        row[3] += c.elevation as f32;
                    }
                    // mean elevation of the neighbours seen in each view
                    for row in f.chunks_exact_mut(GEOMETRY_DIM).filter(|r| r[1] > 0.0) {
                        row[3] /= row[1];
                    }
                    store.insert(scene.scan(), scene.graph.id(node), &f)?;
                }
            }
            Ok(store)
        }
    }
}

/// The `objects` rows of every annotated viewpoint (`own[i]` of `lines[i]`), which the
/// `objects-ahead` and `objects-visible` rows are made from.
struct Around<'a> {
    keys: Vec<(&'a str, &'a str)>,
    index: HashMap<(&'a str, &'a str), usize>,
    own: &'a [Vec<f32>],
    d: usize,
    /// Weight of what the neighbours hold ([`ObjectWeights::ahead`]).
    ahead: f32,
}

impl<'a> Around<'a> {
    fn new(lines: &'a [ObjectLine], own: &'a [Vec<f32>], d: usize, ahead: f32) -> Self {
        let keys: Vec<(&str, &str)> = lines.iter().map(|l| (l.scan.as_str(), l.viewpoint.as_str())).collect();
        Self { index: keys.iter().enumerate().map(|(i, &k)| (k, i)).collect(), keys, own, d, ahead }
    }

    /// Adds `scale` times the features of row `j` in the [`ahead_views`] of `view` to `row`
    /// (one view's `d` values).
    fn add_looking_the_same_way(&self, row: &mut [f32], j: usize, view: usize, scale: f32) {
        let d = self.d;
        for view_b in ahead_views(view) {
            for (x, y) in row.iter_mut().zip(&self.own[j][view_b * d..(view_b + 1) * d]) {
                *x += scale * y;
            }
        }
    }

    /// `objects-ahead`: `base` (row `i`'s own objects), plus, in the view of each navigable
    /// neighbour (its row here: its own objects, or at a further hop its `objects-ahead`),
    /// the neighbours' weight ([`AHEAD_WEIGHT`] by default) times the neighbour's own features in the views that look the same
    /// way ([`ahead_views`]: the candidate view's heading and the two beside it, at the
    /// three elevations, summed and divided by 3). Two neighbours in one view add both (a
    /// sum). Neighbours without annotations add nothing.
    fn ahead(&self, world: &World, i: usize, base: &[f32]) -> Result<Vec<f32>> {
        let (scan, viewpoint) = self.keys[i];
        let d = self.d;
        let mut out = base.to_vec();
        let scene = world.scene(scan)?;
        let Some(node) = scene.graph.try_node(viewpoint) else { return Ok(out) };
        for c in scene.candidates_at(node) {
            let Some(&j) = self.index.get(&(scan, scene.graph.id(c.viewpoint))) else { continue };
            let view = c.view_index as usize;
            self.add_looking_the_same_way(&mut out[view * d..(view + 1) * d], j, view, self.ahead / 3.0);
        }
        Ok(out)
    }

    /// Adds `weight` times row `i`'s room vector to each of its views, and in the view of
    /// each navigable neighbour `weight` times the neighbour's ([`ObjectWeights::rooms`]).
    /// Viewpoints without objects have no room vector and add nothing.
    fn add_rooms(
        &self,
        world: &World,
        i: usize,
        rooms: &[Option<Vec<f32>>],
        weight: f32,
        row: &mut [f32],
    ) -> Result<()> {
        let (scan, viewpoint) = self.keys[i];
        let d = self.d;
        if let Some(own) = &rooms[i] {
            for view in row.chunks_exact_mut(d) {
                for (x, y) in view.iter_mut().zip(own) {
                    *x += weight * y;
                }
            }
        }
        let scene = world.scene(scan)?;
        let Some(node) = scene.graph.try_node(viewpoint) else { return Ok(()) };
        for c in scene.candidates_at(node) {
            let Some(&j) = self.index.get(&(scan, scene.graph.id(c.viewpoint))) else { continue };
            let Some(theirs) = &rooms[j] else { continue };
            let view = c.view_index as usize;
            for (x, y) in row[view * d..(view + 1) * d].iter_mut().zip(theirs) {
                *x += weight * y;
            }
        }
        Ok(())
    }

    /// `objects-visible`: row `i`, plus, in each view `v`, the neighbours' weight times the mean,
    /// over the viewpoints in line of sight within [`VISIBLE_RANGE`] whose direction falls
    /// in `v`, of what they hold in that direction (as [`Self::ahead`]).
    fn visible(&self, world: &World, sight: &SightLines, i: usize) -> Result<Vec<f32>> {
        let (scan, viewpoint) = self.keys[i];
        let d = self.d;
        let mut out = self.own[i].clone();
        let scene = world.scene(scan)?;
        let (Some(node_a), Some(&k)) = (scene.graph.try_node(viewpoint), sight.index.get(viewpoint)) else {
            return Ok(out);
        };
        let a = &sight.records[k];
        let from = scene.graph.position(node_a);
        let mut sums = vec![0f32; NUM_VIEWS * d];
        let mut counts = [0u32; NUM_VIEWS];
        for (b, _) in
            sight.records.iter().zip(&a.visible).filter(|(b, &seen)| seen && b.included && b.image_id != viewpoint)
        {
            let (Some(node_b), Some(&j)) =
                (scene.graph.try_node(&b.image_id), self.index.get(&(scan, b.image_id.as_str())))
            else {
                continue;
            };
            let to = scene.graph.position(node_b);
            if euclidean(from, to) > VISIBLE_RANGE {
                continue;
            }
            let view = closest_view(heading_between(from, to), elevation_between(from, to));
            counts[view] += 1;
            self.add_looking_the_same_way(&mut sums[view * d..(view + 1) * d], j, view, 1.0 / 3.0);
        }
        for (view, &n) in counts.iter().enumerate().filter(|(_, &n)| n > 0) {
            for (x, y) in out[view * d..(view + 1) * d].iter_mut().zip(&sums[view * d..(view + 1) * d]) {
                *x += self.ahead * y / n as f32;
            }
        }
        Ok(out)
    }
}

/// One scan's connectivity records with their line-of-sight lists (`objects-visible`),
/// read once per scan.
struct SightLines {
    records: Vec<vlngpt_common::connectivity::ConnectivityRecord>,
    /// Record index of each viewpoint id.
    index: HashMap<String, usize>,
}

impl SightLines {
    /// Reads `scan`'s connectivity file; an included record whose `visible` list does not
    /// have one entry per record is an error naming the file (the navigation graph accepts
    /// an empty list, which would silently add nothing here).
    fn load(data_dir: &Path, scan: &str) -> Result<Self> {
        let path = vlngpt_common::connectivity::connectivity_path(data_dir, scan);
        let records = vlngpt_common::connectivity::read_records(&path)?;
        for (k, a) in records.iter().enumerate().filter(|(_, r)| r.included) {
            if a.visible.len() != records.len() {
                return Err(Error::invalid(
                    &path,
                    format!(
                        "record {k} ({}): objects-visible needs 'visible' with one entry per record, found {} for {}",
                        a.image_id,
                        a.visible.len(),
                        records.len()
                    ),
                ));
            }
        }
        let index = records.iter().enumerate().map(|(k, r)| (r.image_id.clone(), k)).collect();
        Ok(Self { records, index })
    }
}

/// The room vector ([`room_vector`]) of each annotated viewpoint of `lines`, from the text
/// vectors of its distinct object names (`vectors`) and of [`ROOM_KINDS`] (embedded with
/// `encoder`); the kinds read are logged.
fn room_vectors(
    lines: &[ObjectLine],
    vectors: &HashMap<String, Vec<f32>>,
    encoder: &dyn TextEncoder,
) -> Result<Vec<Option<Vec<f32>>>> {
    let kinds = encoder.embed(&ROOM_KINDS)?;
    let rooms: Vec<Option<Vec<f32>>> = lines
        .iter()
        .map(|l| {
            let names: BTreeSet<String> = l.objects.values().map(|o| o.name.replace('#', " ")).collect();
            let names: Vec<&[f32]> = names.iter().map(|n| vectors[n].as_slice()).collect();
            room_vector(&names, &kinds)
        })
        .collect();
    log_room_kinds(&rooms, &kinds);
    Ok(rooms)
}

/// Cosine of two vectors (0 when either is 0).
fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() / (norm(a) * norm(b)).max(f32::MIN_POSITIVE)
}

/// The room vector of a viewpoint whose distinct object names have the text vectors
/// `names` ([`ObjectWeights::rooms`]): their mean is scored against each of `kinds` (the
/// text vectors of [`ROOM_KINDS`]) by cosine, and the kinds are mixed by the softmax of
/// those scores over [`ROOM_TEMPERATURE`]. `None` without names (or when their mean is 0).
pub fn room_vector(names: &[&[f32]], kinds: &[Vec<f32>]) -> Option<Vec<f32>> {
    let d = kinds.first()?.len();
    let mut mean = vec![0f32; d];
    for v in names {
        for (m, x) in mean.iter_mut().zip(v.iter()) {
            *m += x / names.len() as f32;
        }
    }
    if names.is_empty() || mean.iter().all(|&x| x == 0.0) {
        return None;
    }
    let scores: Vec<f32> = kinds.iter().map(|k| cosine(k, &mean) / ROOM_TEMPERATURE).collect();
    let top = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f32> = scores.iter().map(|s| (s - top).exp()).collect();
    let total: f32 = weights.iter().sum();
    let mut out = vec![0f32; d];
    for (k, w) in kinds.iter().zip(&weights) {
        for (o, x) in out.iter_mut().zip(k) {
            *o += w / total * x;
        }
    }
    Some(out)
}

/// Logs how many viewpoints each room kind is the closest to (the kind whose text vector
/// has the highest cosine with each room vector), so a user sees what the objects were
/// read as.
fn log_room_kinds(rooms: &[Option<Vec<f32>>], kinds: &[Vec<f32>]) {
    let mut counts = vec![0usize; kinds.len()];
    for r in rooms.iter().flatten() {
        let best = kinds.iter().map(|k| cosine(k, r)).enumerate().fold((0, f32::NEG_INFINITY), |best, (i, s)| {
            if s > best.1 {
                (i, s)
            } else {
                best
            }
        });
        counts[best.0] += 1;
    }
    let mut order: Vec<usize> = (0..kinds.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(counts[i]));
    let summary: Vec<String> =
        order.iter().filter(|&&i| counts[i] > 0).map(|&i| format!("{} {}", ROOM_KINDS[i], counts[i])).collect();
    tracing::info!(
        viewpoints = rooms.len(),
        without_objects = rooms.iter().filter(|r| r.is_none()).count(),
        "room kinds read from the objects: {}",
        summary.join(", ")
    );
}

/// The 9 views whose heading is `view`'s or one of the two beside it, at every elevation.
pub fn ahead_views(view: usize) -> impl Iterator<Item = usize> {
    let heading = view % 12;
    (0..3).flat_map(move |level| [11, 0, 1].map(|shift| level * 12 + (heading + shift) % 12))
}

/// The caption sector (0..8, 45 degrees each) containing view `view`'s heading.
pub fn caption_sector(view: usize) -> usize {
    ((view_heading(view).to_degrees() + 1e-9) / 45.0).floor() as usize % 8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_room_vector_mixes_the_kinds_nearest_the_objects() {
        let kinds = vec![vec![1.0, 0.0, 0.0], vec![0.0, 1.0, 0.0], vec![0.0, 0.0, 1.0]];
        // names whose mean points at the first kind: its vector, nearly alone
        let (a, b) = ([1.0, 0.2, 0.0], [1.0, -0.2, 0.0]);
        let room = room_vector(&[&a, &b], &kinds).expect("a room");
        assert!(room[0] > 0.99 && room[1] < 0.01 && room[2] < 0.01, "{room:?}");
        // halfway between two kinds: an even mix of them, the third left out
        let c = [1.0, 1.0, 0.0];
        let room = room_vector(&[&c], &kinds).expect("a room");
        assert!((room[0] - room[1]).abs() < 1e-6 && room[2] < 1e-6 && (room[0] - 0.5).abs() < 1e-3, "{room:?}");
        // softmax of cosines over the temperature: one kind at cosine 0.1 above another
        // weighs e^(0.1 / T) times more
        let t = [1.0, 0.0];
        let kinds2 = vec![vec![1.0, 0.0], vec![0.9, (1.0f32 - 0.81).sqrt()]];
        let room = room_vector(&[&t], &kinds2).expect("a room");
        let ratio = (0.1 / ROOM_TEMPERATURE).exp();
        let w1 = 1.0 / (1.0 + 1.0 / ratio);
        assert!((room[0] - (w1 + (1.0 - w1) * 0.9)).abs() < 1e-4, "{room:?}");
        // no names, or names that cancel out: no room
        assert!(room_vector(&[], &kinds).is_none());
        assert!(room_vector(&[&[1.0, 0.0, 0.0], &[-1.0, 0.0, 0.0]], &kinds).is_none());
    }
}
