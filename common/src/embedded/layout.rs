//! Procedural house layouts: a grid of rooms of named types joined by doors, viewpoints
//! about 1.5–3 m apart inside rooms and in every doorway, and objects placed by room type.
//! A layout becomes an ordinary connectivity file, so the embedded environment runs
//! through exactly the same graph and simulator code as R2R.

use rand::seq::{IndexedRandom, SliceRandom};
use rand::Rng;

use crate::connectivity::ConnectivityRecord;
use crate::geometry::euclidean;

/// Camera height above the floor, metres (as in Matterport3D).
pub const CAMERA_HEIGHT: f64 = 1.5;
/// Maximum length of an edge between two viewpoints of one room, metres.
const MAX_EDGE: f64 = 3.2;
/// Width of a door opening, metres.
const DOOR_WIDTH: f64 = 1.0;

/// A room type and the objects that may furnish it.
#[derive(Debug, Clone, Copy)]
pub struct RoomKind {
    /// Name used in instructions.
    pub name: &'static str,
    /// Objects placed in rooms of this kind.
    pub objects: &'static [&'static str],
}

/// The room types of the embedded houses.
pub const ROOM_KINDS: &[RoomKind] = &[
    RoomKind { name: "kitchen", objects: &["refrigerator", "stove", "kitchen island", "microwave", "sink"] },
    RoomKind { name: "living room", objects: &["sofa", "television", "coffee table", "fireplace", "armchair"] },
    RoomKind { name: "bedroom", objects: &["bed", "wardrobe", "nightstand", "dresser", "floor lamp"] },
    RoomKind { name: "bathroom", objects: &["bathtub", "toilet", "shower", "mirror", "towel rack"] },
    RoomKind { name: "dining room", objects: &["dining table", "chandelier", "china cabinet", "sideboard"] },
    RoomKind { name: "office", objects: &["desk", "office chair", "bookshelf", "computer", "filing cabinet"] },
    RoomKind { name: "hallway", objects: &["painting", "potted plant", "coat rack", "bench"] },
    RoomKind { name: "laundry room", objects: &["washing machine", "dryer", "ironing board", "laundry basket"] },
    RoomKind { name: "gym", objects: &["treadmill", "exercise bike", "weight rack", "yoga mat"] },
    RoomKind { name: "game room", objects: &["pool table", "piano", "dartboard", "arcade machine"] },
];

/// Every object name, in a fixed order (the codebook index of an object).
pub fn object_names() -> Vec<&'static str> {
    let mut names: Vec<&'static str> = ROOM_KINDS.iter().flat_map(|k| k.objects.iter().copied()).collect();
    names.sort_unstable();
    names.dedup();
    names
}

/// An axis-aligned room.
#[derive(Debug, Clone)]
pub struct Room {
    /// Index into [`ROOM_KINDS`].
    pub kind: usize,
    /// Minimum corner (x, y), metres.
    pub min: [f64; 2],
    /// Maximum corner (x, y), metres.
    pub max: [f64; 2],
}

impl Room {
    /// Whether a point lies inside the room.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.min[0] && p[0] <= self.max[0] && p[1] >= self.min[1] && p[1] <= self.max[1]
    }

    /// Room type name.
    pub fn name(&self) -> &'static str {
        ROOM_KINDS[self.kind].name
    }
}

/// A door: an opening of [`DOOR_WIDTH`] on the wall shared by two rooms.
#[derive(Debug, Clone)]
pub struct Door {
    /// The two rooms.
    pub rooms: [usize; 2],
    /// Centre of the opening.
    pub center: [f64; 2],
    /// Whether the wall is vertical (constant x) or horizontal (constant y).
    pub vertical_wall: bool,
}

/// A piece of furniture.
#[derive(Debug, Clone)]
pub struct Object {
    /// Object name (an entry of the room kind's list).
    pub name: &'static str,
    /// The room it stands in.
    pub room: usize,
    /// Position (x, y, z), metres.
    pub position: [f64; 3],
}

/// Where a viewpoint stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Place {
    /// Inside a room.
    Room(usize),
    /// In a doorway.
    Door(usize),
}

/// A viewpoint of a house.
#[derive(Debug, Clone)]
pub struct HouseViewpoint {
    /// Viewpoint id.
    pub id: String,
    /// Camera position.
    pub position: [f64; 3],
    /// Room or doorway.
    pub place: Place,
}

/// One generated house.
#[derive(Debug, Clone)]
pub struct House {
    /// Scan id.
    pub scan: String,
    /// Rooms.
    pub rooms: Vec<Room>,
    /// Doors.
    pub doors: Vec<Door>,
    /// Objects.
    pub objects: Vec<Object>,
    /// Viewpoints.
    pub viewpoints: Vec<HouseViewpoint>,
    /// Undirected edges between viewpoint indices.
    pub edges: Vec<(usize, usize)>,
}

impl House {
    /// Generates a house with `rng`.
    pub fn generate(scan: &str, rng: &mut impl Rng) -> Self {
        let cols = rng.random_range(2..=4usize);
        let rows = rng.random_range(2..=3usize);
        let widths: Vec<f64> = (0..cols).map(|_| rng.random_range(3.6..6.8)).collect();
        let heights: Vec<f64> = (0..rows).map(|_| rng.random_range(3.6..6.8)).collect();
        let xs = cumulative(&widths);
        let ys = cumulative(&heights);
        let kinds = assign_kinds(cols * rows, rng);
        let mut rooms = Vec::with_capacity(cols * rows);
        for r in 0..rows {
            for c in 0..cols {
                rooms.push(Room { kind: kinds[r * cols + c], min: [xs[c], ys[r]], max: [xs[c + 1], ys[r + 1]] });
            }
        }
        let doors = place_doors(cols, rows, &rooms, rng);
        let objects = place_objects(&rooms, rng);
        let mut viewpoints = Vec::new();
        for (index, room) in rooms.iter().enumerate() {
            for p in room_grid(room, rng) {
                viewpoints.push((p, Place::Room(index)));
            }
        }
        for (index, door) in doors.iter().enumerate() {
            viewpoints.push((door.center, Place::Door(index)));
        }
        let mut order: Vec<usize> = (0..viewpoints.len()).collect();
        order.shuffle(rng);
        let viewpoints: Vec<HouseViewpoint> = order
            .iter()
            .enumerate()
            .map(|(i, &k)| {
                let (p, place) = viewpoints[k];
                HouseViewpoint {
                    id: format!("{scan}{i:03x}{:08x}", rng.random::<u32>()),
                    position: [p[0], p[1], CAMERA_HEIGHT],
                    place,
                }
            })
            .collect();
        let edges = connect(&viewpoints, &doors);
        Self { scan: scan.to_string(), rooms, doors, objects, viewpoints, edges }
    }

    /// The room a point lies in, if any.
    pub fn room_at(&self, p: [f64; 2]) -> Option<usize> {
        self.rooms.iter().position(|r| r.contains(p))
    }

    /// The room a viewpoint belongs to (a doorway belongs to its first room).
    pub fn room_of(&self, viewpoint: usize) -> usize {
        match self.viewpoints[viewpoint].place {
            Place::Room(r) => r,
            Place::Door(d) => self.doors[d].rooms[0],
        }
    }

    /// Whether `to` can be seen from `from` (standing in room `room`): same room, or the
    /// line of sight passes through a door of the wall between the two rooms.
    pub fn line_of_sight(&self, from: [f64; 2], room: usize, to: [f64; 2]) -> bool {
        let Some(target_room) = self.room_at(to) else { return false };
        if target_room == room {
            return true;
        }
        self.doors.iter().any(|door| {
            let [a, b] = door.rooms;
            if !((a == room && b == target_room) || (b == room && a == target_room)) {
                return false;
            }
            let (axis, other) = if door.vertical_wall { (0, 1) } else { (1, 0) };
            let wall = door.center[axis];
            let (s, e) = (from[axis] - wall, to[axis] - wall);
            if s * e > 0.0 || (s - e).abs() < 1e-9 {
                return false;
            }
            let t = s / (s - e);
            let crossing = from[other] + t * (to[other] - from[other]);
            (crossing - door.center[other]).abs() <= DOOR_WIDTH / 2.0
        })
    }

    /// The layout as Matterport3D connectivity records.
    pub fn connectivity(&self) -> Vec<ConnectivityRecord> {
        let n = self.viewpoints.len();
        let mut unobstructed = vec![vec![false; n]; n];
        for &(a, b) in &self.edges {
            unobstructed[a][b] = true;
            unobstructed[b][a] = true;
        }
        self.viewpoints
            .iter()
            .zip(unobstructed)
            .map(|(v, row)| {
                let [x, y, z] = v.position;
                ConnectivityRecord {
                    image_id: v.id.clone(),
                    pose: vec![1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0],
                    included: true,
                    visible: row.clone(),
                    unobstructed: row,
                    height: Some(CAMERA_HEIGHT),
                }
            })
            .collect()
    }
}

fn cumulative(sizes: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0];
    for s in sizes {
        out.push(out[out.len() - 1] + s);
    }
    out
}

/// Room kinds for `count` rooms: a mix with at most two of a kind, so instructions that
/// name rooms are usually unambiguous.
fn assign_kinds(count: usize, rng: &mut impl Rng) -> Vec<usize> {
    let mut distinct: Vec<usize> = (0..ROOM_KINDS.len()).collect();
    distinct.shuffle(rng);
    let mut kinds: Vec<usize> = distinct.into_iter().take(count).collect();
    let mut repeats: Vec<usize> = (0..ROOM_KINDS.len()).collect();
    repeats.shuffle(rng);
    kinds.extend(repeats.into_iter().take(count - kinds.len()));
    kinds.shuffle(rng);
    kinds
}

/// A random spanning tree of the room grid plus some extra doors.
fn place_doors(cols: usize, rows: usize, rooms: &[Room], rng: &mut impl Rng) -> Vec<Door> {
    let mut walls: Vec<(usize, usize)> = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let i = r * cols + c;
            if c + 1 < cols {
                walls.push((i, i + 1));
            }
            if r + 1 < rows {
                walls.push((i, i + cols));
            }
        }
    }
    walls.shuffle(rng);
    let mut component: Vec<usize> = (0..rooms.len()).collect();
    let mut chosen = Vec::new();
    let mut rest = Vec::new();
    for (a, b) in walls {
        let (ca, cb) = (component[a], component[b]);
        if ca != cb {
            for c in component.iter_mut() {
                if *c == cb {
                    *c = ca;
                }
            }
            chosen.push((a, b));
        } else {
            rest.push((a, b));
        }
    }
    for wall in rest {
        if rng.random_bool(0.3) {
            chosen.push(wall);
        }
    }
    chosen
        .into_iter()
        .map(|(a, b)| {
            let (ra, rb) = (&rooms[a], &rooms[b]);
            let vertical_wall = (ra.max[0] - rb.min[0]).abs() < 1e-9;
            let center = if vertical_wall {
                let lo = ra.min[1].max(rb.min[1]) + 1.0;
                let hi = ra.max[1].min(rb.max[1]) - 1.0;
                [ra.max[0], rng.random_range(lo..hi.max(lo + 1e-6))]
            } else {
                let lo = ra.min[0].max(rb.min[0]) + 1.0;
                let hi = ra.max[0].min(rb.max[0]) - 1.0;
                [rng.random_range(lo..hi.max(lo + 1e-6)), ra.max[1]]
            };
            Door { rooms: [a, b], center, vertical_wall }
        })
        .collect()
}

/// Two to four distinct objects per room, near the walls.
fn place_objects(rooms: &[Room], rng: &mut impl Rng) -> Vec<Object> {
    let mut objects = Vec::new();
    for (index, room) in rooms.iter().enumerate() {
        let names = ROOM_KINDS[room.kind].objects;
        let count = rng.random_range(2..=names.len().min(4));
        let picked: Vec<&&str> = names.choose_multiple(rng, count).collect();
        for name in picked {
            let margin = 0.5;
            let mut x = rng.random_range(room.min[0] + margin..room.max[0] - margin);
            let mut y = rng.random_range(room.min[1] + margin..room.max[1] - margin);
            // push towards the nearest wall
            if rng.random_bool(0.5) {
                x = if x - room.min[0] < room.max[0] - x { room.min[0] + margin } else { room.max[0] - margin };
            } else {
                y = if y - room.min[1] < room.max[1] - y { room.min[1] + margin } else { room.max[1] - margin };
            }
            let z = match *name {
                "chandelier" | "painting" | "mirror" | "dartboard" | "television" => rng.random_range(1.6..2.3),
                _ => rng.random_range(0.3..1.0),
            };
            objects.push(Object { name, room: index, position: [x, y, z] });
        }
    }
    objects
}

/// Viewpoint positions of a room: a jittered grid about 2.2 m apart.
fn room_grid(room: &Room, rng: &mut impl Rng) -> Vec<[f64; 2]> {
    let spacing = 2.2;
    let w = room.max[0] - room.min[0];
    let h = room.max[1] - room.min[1];
    let nx = ((w - 1.2) / spacing).round().max(1.0) as usize;
    let ny = ((h - 1.2) / spacing).round().max(1.0) as usize;
    let mut points = Vec::with_capacity(nx * ny);
    for i in 0..nx {
        for j in 0..ny {
            let x = room.min[0] + w * (i as f64 + 0.5) / nx as f64 + rng.random_range(-0.25..0.25);
            let y = room.min[1] + h * (j as f64 + 0.5) / ny as f64 + rng.random_range(-0.25..0.25);
            points.push([x, y]);
        }
    }
    points
}

/// Edges: viewpoints of one room within [`MAX_EDGE`] of each other; each doorway to the
/// viewpoints of its two rooms within [`MAX_EDGE`], and always to the nearest one of each.
fn connect(viewpoints: &[HouseViewpoint], doors: &[Door]) -> Vec<(usize, usize)> {
    let mut edges = Vec::new();
    let n = viewpoints.len();
    for a in 0..n {
        for b in a + 1..n {
            if let (Place::Room(ra), Place::Room(rb)) = (viewpoints[a].place, viewpoints[b].place) {
                if ra == rb && euclidean(viewpoints[a].position, viewpoints[b].position) <= MAX_EDGE {
                    edges.push((a, b));
                }
            }
        }
    }
    for (d, door) in viewpoints.iter().enumerate().filter_map(|(i, v)| match v.place {
        Place::Door(k) => Some((i, &doors[k])),
        Place::Room(_) => None,
    }) {
        for room in door.rooms {
            let mut members: Vec<(f64, usize)> = viewpoints
                .iter()
                .enumerate()
                .filter(|(_, v)| v.place == Place::Room(room))
                .map(|(i, v)| (euclidean(v.position, viewpoints[d].position), i))
                .collect();
            members.sort_by(|x, y| x.0.total_cmp(&y.0));
            for (k, &(dist, i)) in members.iter().enumerate() {
                if k == 0 || dist <= MAX_EDGE {
                    edges.push((d.min(i), d.max(i)));
                }
            }
        }
    }
    edges.sort_unstable();
    edges.dedup();
    edges
}
