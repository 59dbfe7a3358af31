//! Instructions for embedded episodes, generated from the path itself: the initial turn,
//! the rooms left, crossed and entered, the sharp turns along the way, and the landmark at
//! the goal, each phrased from a pool of wordings so no two instructions need read alike.

use rand::seq::IndexedRandom;
use rand::Rng;

use super::layout::{House, Place};
use crate::geometry::{heading_between, wrap_signed};

enum Event {
    Turn(f64),
    Leave(usize),
    Cross(usize),
    Enter(usize),
    Pass(&'static str),
}

fn pick<'a>(rng: &mut impl Rng, options: &[&'a str]) -> &'a str {
    options.choose(rng).copied().unwrap_or_default()
}

fn turn_phrase(delta: f64, rng: &mut impl Rng) -> String {
    let degrees = delta.to_degrees();
    if degrees.abs() > 135.0 {
        pick(rng, &["turn around", "turn back", "face the opposite direction"]).to_string()
    } else {
        let side = if degrees > 0.0 { "right" } else { "left" };
        match rng.random_range(0..4) {
            0 => format!("turn {side}"),
            1 => format!("take a {side}"),
            2 => format!("make a {side} turn"),
            _ => format!("go {side}"),
        }
    }
}

/// What an instruction says about a route, as it is generated: the events along the path
/// (initial turn, rooms left, crossed and entered, sharp turns, landmarks passed), the goal
/// room and the landmark at the goal with its distance.
struct Route {
    events: Vec<Event>,
    start_room: usize,
    goal_room: usize,
    landmark: Option<(f64, &'static str)>,
}

/// The route of `path`; landmarks passed on the way are drawn with `rng` (none without).
fn route(house: &House, path: &[usize], start_heading: f64, mut rng: Option<&mut dyn rand::RngCore>) -> Route {
    let pos = |i: usize| house.viewpoints[path[i]].position;
    let headings: Vec<f64> = (0..path.len() - 1).map(|i| heading_between(pos(i), pos(i + 1))).collect();
    let mut events = Vec::new();
    let initial = wrap_signed(headings[0] - start_heading);
    if initial.abs() > 45f64.to_radians() {
        events.push(Event::Turn(initial));
    }
    let mut room = house.room_of(path[0]);
    let start_room = room;
    let mut turns = 0;
    for i in 1..path.len() {
        if let Place::Room(r) = house.viewpoints[path[i]].place {
            if r != room {
                events.push(if room == start_room { Event::Leave(room) } else { Event::Cross(room) });
                room = r;
            }
        }
        if i + 1 < path.len() && rng.as_mut().is_some_and(|r| r.random_bool(0.25)) {
            let here = pos(i);
            if let Some(o) = house.objects.iter().find(|o| {
                let d = [o.position[0] - here[0], o.position[1] - here[1]];
                (d[0] * d[0] + d[1] * d[1]).sqrt() < 1.6
            }) {
                events.push(Event::Pass(o.name));
            }
        }
        if i + 1 < path.len() && turns < 2 {
            let delta = wrap_signed(headings[i] - headings[i - 1]);
            if delta.abs() > 50f64.to_radians() {
                events.push(Event::Turn(delta));
                turns += 1;
            }
        }
    }
    let goal_room = room;
    if goal_room != start_room {
        events.push(Event::Enter(goal_room));
    }
    let goal = pos(path.len() - 1);
    let landmark = house
        .objects
        .iter()
        .filter(|o| o.room == goal_room)
        .map(|o| {
            let d = [o.position[0] - goal[0], o.position[1] - goal[1]];
            ((d[0] * d[0] + d[1] * d[1]).sqrt(), o.name)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0));
    Route { events, start_room, goal_room, landmark }
}

/// The part of an instruction that does not depend on wording or on the landmarks passed:
/// the sides of the turns, the kinds of the rooms left, crossed and entered, the goal's
/// landmark and how near it is. Two routes with the same signature read alike to anyone
/// who ignores phrasing (see [`super::instruction_ceiling`]).
pub fn signature(house: &House, path: &[usize], start_heading: f64) -> String {
    let r = route(house, path, start_heading, None);
    let mut parts: Vec<String> = r
        .events
        .iter()
        .map(|e| match *e {
            Event::Turn(d) if d.to_degrees().abs() > 135.0 => "around".to_string(),
            Event::Turn(d) => if d > 0.0 { "right" } else { "left" }.to_string(),
            Event::Leave(room) => format!("leave {}", house.rooms[room].name()),
            Event::Cross(room) => format!("cross {}", house.rooms[room].name()),
            Event::Enter(room) => format!("enter {}", house.rooms[room].name()),
            Event::Pass(name) => format!("pass {name}"),
        })
        .collect();
    if r.goal_room == r.start_room {
        parts.push(format!("within {}", house.rooms[r.start_room].name()));
    }
    parts.push(match r.landmark {
        Some((d, name)) if d < 2.0 => format!("next to {name}"),
        Some((_, name)) => format!("near {name} in {}", house.rooms[r.goal_room].name()),
        None => format!("inside {}", house.rooms[r.goal_room].name()),
    });
    parts.join(" / ")
}

/// An instruction for walking `path` (viewpoint indices of `house`) starting with heading
/// `start_heading`.
pub fn describe(house: &House, path: &[usize], start_heading: f64, rng: &mut impl Rng) -> String {
    let Route { events, start_room, goal_room, landmark } =
        route(house, path, start_heading, Some(rng as &mut dyn rand::RngCore));

    let mut clauses: Vec<String> = Vec::new();
    for event in &events {
        let clause = match *event {
            Event::Turn(delta) => turn_phrase(delta, rng),
            Event::Leave(r) => {
                format!("{} the {}", pick(rng, &["exit", "walk out of", "leave", "go out of"]), house.rooms[r].name())
            }
            Event::Cross(r) => format!(
                "{} the {}",
                pick(rng, &["go through", "walk across", "pass through", "cross"]),
                house.rooms[r].name()
            ),
            Event::Enter(r) => {
                format!("{} the {}", pick(rng, &["enter", "go into", "walk into", "step into"]), house.rooms[r].name())
            }
            Event::Pass(name) => format!("{} the {name}", pick(rng, &["walk past", "go past", "pass"])),
        };
        clauses.push(clause);
    }
    if goal_room == start_room {
        let name = house.rooms[start_room].name();
        let clause =
            format!("{} the {name}", pick(rng, &["walk across", "move through", "continue through", "walk along"]));
        clauses.insert(clauses.len().min(1), clause);
    }
    let ending = match landmark {
        Some((dist, name)) if dist < 2.0 => {
            format!(
                "{} the {name}",
                pick(rng, &["stop next to", "wait by", "stop in front of", "stop beside", "wait next to"])
            )
        }
        Some((_, name)) => {
            format!(
                "{} the {name} in the {}",
                pick(rng, &["stop near", "wait close to", "stop a few steps from"]),
                house.rooms[goal_room].name()
            )
        }
        None => format!("stop inside the {}", house.rooms[goal_room].name()),
    };
    clauses.push(ending);

    let mut text = String::new();
    if rng.random_bool(0.5) {
        // One sentence joined with commas and "then".
        for (i, clause) in clauses.iter().enumerate() {
            if i == 0 {
                text.push_str(clause);
            } else if i + 1 == clauses.len() {
                text.push_str(pick(rng, &[" and ", ", then ", ". "]));
                text.push_str(clause);
            } else {
                text.push_str(pick(rng, &[", ", " and ", ", then "]));
                text.push_str(clause);
            }
        }
        text.push('.');
    } else {
        // One short sentence per clause.
        for clause in &clauses {
            text.push_str(clause);
            text.push_str(". ");
        }
    }
    sentence_case(text.trim())
}

/// Capitalises the first letter of each sentence.
fn sentence_case(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut capitalise = true;
    for c in text.chars() {
        if capitalise && c.is_alphabetic() {
            out.extend(c.to_uppercase());
            capitalise = false;
        } else {
            out.push(c);
        }
        if c == '.' {
            capitalise = true;
        }
    }
    out
}
