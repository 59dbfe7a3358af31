//! Observation features of the embedded houses: for each of the 36 views, a mix of the
//! codebook vectors of what lies in that direction — the room the view looks into (or its
//! own room's wall), doors, and the objects in sight weighted by angle and distance — plus
//! Gaussian noise. The codebook is fixed by its own seed, the same for every house, so a
//! policy can learn what "kitchen" or "sofa" looks like and transfer it to unseen houses.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::layout::{object_names, House, ROOM_KINDS};
use crate::geometry::{view_elevation, view_heading, wrap_signed, NUM_VIEWS};

/// Seed of the codebook; independent of the house seed.
pub const CODEBOOK_SEED: u64 = 0x5EED_C0DE_B00C;

/// Unit vectors for room kinds, objects, doors and walls.
#[derive(Debug, Clone)]
pub struct Codebook {
    dim: usize,
    rooms: Vec<Vec<f32>>,
    objects: Vec<Vec<f32>>,
    object_names: Vec<&'static str>,
    door: Vec<f32>,
    wall: Vec<f32>,
}

/// A standard normal sample (Box–Muller).
pub(crate) fn gaussian(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn unit_vector(dim: usize, rng: &mut impl Rng) -> Vec<f32> {
    let v: Vec<f64> = (0..dim).map(|_| gaussian(rng)).collect();
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    v.iter().map(|x| (x / norm) as f32).collect()
}

impl Codebook {
    /// The codebook of width `dim`.
    pub fn new(dim: usize) -> Self {
        let mut rng = Pcg64Mcg::seed_from_u64(CODEBOOK_SEED ^ dim as u64);
        let rooms = ROOM_KINDS.iter().map(|_| unit_vector(dim, &mut rng)).collect();
        let object_names = object_names();
        let objects = object_names.iter().map(|_| unit_vector(dim, &mut rng)).collect();
        let door = unit_vector(dim, &mut rng);
        let wall = unit_vector(dim, &mut rng);
        Self { dim, rooms, objects, object_names, door, wall }
    }

    /// Feature width.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Vector of a room kind.
    pub fn room(&self, kind: usize) -> &[f32] {
        &self.rooms[kind]
    }

    /// Vector of an object name (`None` for a name not in the catalogue).
    pub fn object(&self, name: &str) -> Option<&[f32]> {
        self.object_names.iter().position(|n| *n == name).map(|i| self.objects[i].as_slice())
    }
}

fn add_scaled(out: &mut [f32], v: &[f32], w: f64) {
    let w = w as f32;
    for (o, x) in out.iter_mut().zip(v) {
        *o += w * x;
    }
}

/// Angular selectivity of a view for a direction `dh`, `de` away from its centre.
fn view_weight(dh: f64, de: f64) -> f64 {
    let h = dh.cos().max(0.0).powi(6);
    let e = de.cos().max(0.0).powi(8);
    h * e
}

/// The `[36, dim]` features of viewpoint `viewpoint` of `house`, row-major.
pub fn viewpoint_features(
    house: &House,
    viewpoint: usize,
    codebook: &Codebook,
    noise: f64,
    rng: &mut impl Rng,
) -> Vec<f32> {
    let dim = codebook.dim();
    let v = &house.viewpoints[viewpoint];
    let p = [v.position[0], v.position[1]];
    let room = house.room_of(viewpoint);
    let mut out = vec![0f32; NUM_VIEWS * dim];
    for (view, row) in out.chunks_exact_mut(dim).enumerate() {
        let heading = view_heading(view);
        let elevation = view_elevation(view);
        let dir = [heading.sin(), heading.cos()];
        // What the view looks into: the room 2.5 m ahead if visible, else its own wall.
        let ahead = [p[0] + 2.5 * dir[0], p[1] + 2.5 * dir[1]];
        let level_weight = match view / 12 {
            0 => 0.8, // floor of the own room dominates looking down
            1 => 1.0,
            _ => 0.5,
        };
        match house.room_at(ahead).filter(|_| house.line_of_sight(p, room, ahead)) {
            Some(r) if r != room => {
                add_scaled(row, codebook.room(house.rooms[r].kind), level_weight);
                add_scaled(row, codebook.room(house.rooms[room].kind), 0.3);
            }
            Some(_) => add_scaled(row, codebook.room(house.rooms[room].kind), level_weight),
            None => {
                add_scaled(row, codebook.room(house.rooms[room].kind), 0.6 * level_weight);
                add_scaled(row, &codebook.wall, 0.4 * level_weight);
            }
        }
        for door in &house.doors {
            if !door.rooms.contains(&room) {
                continue;
            }
            let d = [door.center[0] - p[0], door.center[1] - p[1]];
            let dist = (d[0] * d[0] + d[1] * d[1]).sqrt();
            if dist < 0.3 {
                continue;
            }
            let dh = wrap_signed(d[0].atan2(d[1]) - heading);
            let de = (0.0f64).atan2(dist) - elevation;
            add_scaled(row, &codebook.door, 0.8 * view_weight(dh, de) / (1.0 + 0.3 * dist));
        }
        for object in &house.objects {
            let q = [object.position[0], object.position[1]];
            if !house.line_of_sight(p, room, q) {
                continue;
            }
            let d = [q[0] - p[0], q[1] - p[1]];
            let dist = (d[0] * d[0] + d[1] * d[1]).sqrt().max(0.2);
            let dh = wrap_signed(d[0].atan2(d[1]) - heading);
            let de = (object.position[2] - v.position[2]).atan2(dist) - elevation;
            if let Some(code) = codebook.object(object.name) {
                add_scaled(row, code, 1.5 * view_weight(dh, de) / (1.0 + 0.35 * dist));
            }
        }
        for x in row.iter_mut() {
            *x += (noise * gaussian(rng)) as f32;
        }
    }
    out
}
