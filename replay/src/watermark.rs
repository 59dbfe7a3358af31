//! Idempotency watermarks: for each actor, the highest stored sequence and which of the
//! [`WINDOW`] sequences below it are stored too. An insert is a duplicate only if its own
//! sequence is known to be stored, so sequences that arrive out of order within the window
//! are stored (5, 3, 4, 6 stores all four); one further below the window cannot be told
//! from a stored one and is refused, never acknowledged as a duplicate.
//!
//! The shard keeps at most `max_watermarks` actors; when it forgets some it counts them
//! ([`Watermarks::pruned`]), and a *retried* insert from an actor it does not know is then
//! refused: it may be a retry of something stored before that actor was forgotten.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Sequences below an actor's highest stored one whose state is kept: more than a writer
/// can have in flight to all shards together (256 per shard), so a resend after a crash is
/// always judged exactly.
pub const WINDOW: u64 = 1024;

/// Words of the window bitmap.
const WORDS: usize = (WINDOW / 64) as usize;

/// The largest sequence a shard accepts: a jump to `u64::MAX` would leave that actor no
/// sequence above its watermark. Far above anything an actor numbers in its lifetime.
pub const MAX_SEQUENCE: u64 = 1 << 48;

/// One actor's watermark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Watermark {
    /// The highest stored sequence.
    pub high: u64,
    /// Bit `i` (word `i / 64`, bit `i % 64`) set: sequence `high - 1 - i` is stored.
    pub below: [u64; WORDS],
}

/// What a watermark says of a sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Seen {
    /// Not stored: store it.
    New,
    /// Stored already: a retry, dropped.
    Stored,
    /// More than [`WINDOW`] below the highest stored sequence: unknown, refused.
    BeforeWindow {
        /// The actor's highest stored sequence.
        high: u64,
    },
}

impl Watermark {
    /// The watermark of an actor whose only stored sequence is `seq`.
    pub fn first(seq: u64) -> Self {
        Self { high: seq, below: [0; WORDS] }
    }

    /// A watermark from a log written before windows were kept: everything up to `high`
    /// counts as stored (what that log's shard assumed).
    pub fn legacy(high: u64) -> Self {
        Self { high, below: [u64::MAX; WORDS] }
    }

    fn bit(&self, i: u64) -> bool {
        self.below[(i / 64) as usize] >> (i % 64) & 1 == 1
    }

    fn set(&mut self, i: u64) {
        self.below[(i / 64) as usize] |= 1 << (i % 64);
    }

    /// Moves every bit `n` places up (to greater distances), dropping what leaves the window.
    fn shift_up(&mut self, n: u64) {
        if n >= WINDOW {
            self.below = [0; WORDS];
            return;
        }
        let (words, bits) = ((n / 64) as usize, (n % 64) as u32);
        let old = self.below;
        for j in 0..WORDS {
            let lo = j.checked_sub(words).map_or(0, |k| old[k]);
            let carry = match j.checked_sub(words + 1) {
                Some(k) if bits > 0 => old[k] >> (64 - bits),
                _ => 0,
            };
            self.below[j] = if bits == 0 { lo } else { (lo << bits) | carry };
        }
    }

    /// Whether `seq` is stored.
    pub fn seen(&self, seq: u64) -> Seen {
        if seq > self.high {
            return Seen::New;
        }
        let distance = self.high - seq;
        if distance == 0 {
            Seen::Stored
        } else if distance <= WINDOW {
            if self.bit(distance - 1) {
                Seen::Stored
            } else {
                Seen::New
            }
        } else {
            Seen::BeforeWindow { high: self.high }
        }
    }

    /// Notes `seq` as stored (a sequence before the window changes nothing).
    pub fn record(&mut self, seq: u64) {
        if seq > self.high {
            let shift = seq - self.high;
            self.shift_up(shift);
            // the old high moves to distance `shift`
            if shift <= WINDOW {
                self.set(shift - 1);
            }
            self.high = seq;
        } else {
            let distance = self.high - seq;
            if (1..=WINDOW).contains(&distance) {
                self.set(distance - 1);
            }
        }
    }

    /// The stored sequences it knows, highest first.
    pub fn stored(&self) -> impl Iterator<Item = u64> + '_ {
        let high = self.high;
        std::iter::once(high)
            .chain((0..WINDOW).filter(move |&i| self.bit(i)).filter_map(move |i| high.checked_sub(i + 1)))
    }

    /// The union of both (what the lower one knows beyond the higher one's window is lost).
    pub fn merge(&mut self, other: &Watermark) {
        let (mut high, low) = if self.high >= other.high { (*self, *other) } else { (*other, *self) };
        let distance = high.high - low.high;
        // the lower one's bits, counted from the higher high
        let mut shifted = low;
        shifted.shift_up(distance);
        for (w, x) in high.below.iter_mut().zip(shifted.below) {
            *w |= x;
        }
        if (1..=WINDOW).contains(&distance) {
            high.set(distance - 1);
        }
        *self = high;
    }
}

/// The watermarks of a shard.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Watermarks {
    /// Per actor id.
    pub actors: BTreeMap<String, Watermark>,
    /// Actors forgotten so far (the shard's lifetime, across restarts).
    pub pruned: u64,
}

/// What the watermarks make of an insert.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Admission {
    /// Not stored yet: store it.
    Store,
    /// Stored already: drop it, acknowledged as a duplicate.
    Duplicate,
    /// Whether it is stored cannot be told: refuse it (the reason names the field).
    Refuse(String),
}

/// [`Watermarks::check`] against one actor's watermark (`None`: unknown) and the count of
/// actors forgotten.
pub fn check(mark: Option<&Watermark>, pruned: u64, actor: &str, seq: u64, retry: bool) -> Admission {
    match mark {
        Some(w) => match w.seen(seq) {
            Seen::New => Admission::Store,
            Seen::Stored => Admission::Duplicate,
            Seen::BeforeWindow { high } => Admission::Refuse(format!(
                "InsertRequest.sequence: {seq} is more than {WINDOW} below the highest stored sequence \
                     {high} of actor '{actor}', so whether it is stored cannot be told; refused"
            )),
        },
        None if retry && pruned > 0 => Admission::Refuse(format!(
            "InsertRequest.retry: this shard no longer keeps the watermark of actor '{actor}' ({} actors \
                 forgotten under --max-watermarks), so whether the retried sequence {seq} is stored cannot be \
                 told; refused",
            pruned
        )),
        None => Admission::Store,
    }
}

/// The record's JSON form: `{"v": 3, "actors": {"<id>": [high, [word, ...]]}, "pruned": n}`,
/// the window's words from distance 1 up, trailing zero words left out.
#[derive(Serialize, Deserialize)]
struct Stored {
    v: u32,
    actors: BTreeMap<String, (u64, Vec<u64>)>,
    pruned: u64,
}

/// Version 2, a 64-sequence window: `{"v": 2, "actors": {"<id>": [high, word]}, ...}`.
#[derive(Deserialize)]
struct StoredV2 {
    v: u32,
    actors: BTreeMap<String, (u64, u64)>,
    pruned: u64,
}

impl Watermarks {
    /// No actor known.
    pub fn new() -> Self {
        Self::default()
    }

    /// Actors known.
    pub fn len(&self) -> usize {
        self.actors.len()
    }

    /// Whether no actor is known.
    pub fn is_empty(&self) -> bool {
        self.actors.is_empty()
    }

    /// `actor`'s watermark.
    pub fn get(&self, actor: &str) -> Option<&Watermark> {
        self.actors.get(actor)
    }

    /// Notes `seq` of `actor` as stored.
    pub fn record(&mut self, actor: &str, seq: u64) {
        match self.actors.get_mut(actor) {
            Some(w) => w.record(seq),
            None => {
                self.actors.insert(actor.to_string(), Watermark::first(seq));
            }
        }
    }

    /// Adds what `other` knows (the union per actor; the larger pruned count).
    pub fn merge(&mut self, other: Watermarks) {
        for (actor, w) in other.actors {
            match self.actors.get_mut(&actor) {
                Some(mine) => mine.merge(&w),
                None => {
                    self.actors.insert(actor, w);
                }
            }
        }
        self.pruned = self.pruned.max(other.pruned);
    }

    /// Whether `seq` of `actor` must be stored, is a duplicate, or is refused.
    /// `retry`: the client says it sent this insert before.
    pub fn check(&self, actor: &str, seq: u64, retry: bool) -> Admission {
        check(self.actors.get(actor), self.pruned, actor, seq, retry)
    }

    /// The record payload.
    pub fn to_json(&self) -> Vec<u8> {
        let stored = Stored {
            v: 3,
            actors: self
                .actors
                .iter()
                .map(|(a, w)| {
                    let used = w.below.iter().rposition(|&x| x != 0).map_or(0, |i| i + 1);
                    (a.clone(), (w.high, w.below[..used].to_vec()))
                })
                .collect(),
            pruned: self.pruned,
        };
        // a map of strings to integers always serializes
        serde_json::to_vec(&stored).unwrap_or_default()
    }

    /// Reads a record payload: this form, version 2 (a one-word window), or the older
    /// `{"<id>": high}`.
    pub fn from_json(payload: &[u8]) -> Result<Self, String> {
        if let Some(s) = serde_json::from_slice::<StoredV2>(payload).ok().filter(|s| s.v == 2) {
            let actors = s
                .actors
                .into_iter()
                .map(|(a, (high, word))| {
                    let mut below = [0; WORDS];
                    below[0] = word;
                    (a, Watermark { high, below })
                })
                .collect();
            return Ok(Self { actors, pruned: s.pruned });
        }
        if let Ok(s) = serde_json::from_slice::<Stored>(payload) {
            if s.v != 3 {
                return Err(format!("watermarks record version {}, expected 3", s.v));
            }
            let mut actors = BTreeMap::new();
            for (a, (high, words)) in s.actors {
                if words.len() > WORDS {
                    return Err(format!("watermark of '{a}': {} window words, at most {WORDS}", words.len()));
                }
                let mut below = [0; WORDS];
                below[..words.len()].copy_from_slice(&words);
                actors.insert(a, Watermark { high, below });
            }
            return Ok(Self { actors, pruned: s.pruned });
        }
        let legacy: BTreeMap<String, u64> = serde_json::from_slice(payload).map_err(|e| e.to_string())?;
        Ok(Self { actors: legacy.into_iter().map(|(a, h)| (a, Watermark::legacy(h))).collect(), pruned: 0 })
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    #[test]
    fn out_of_order_sequences_inside_the_window_are_new_once() {
        let mut w = Watermark::first(5);
        assert_eq!(w.seen(3), Seen::New);
        w.record(3);
        assert_eq!(w.seen(3), Seen::Stored);
        assert_eq!(w.seen(4), Seen::New);
        w.record(4);
        w.record(6);
        for s in 3..=6 {
            assert_eq!(w.seen(s), Seen::Stored, "{s}");
        }
        assert_eq!(w.seen(2), Seen::New);
        w.record(200);
        assert_eq!(w.seen(6), Seen::Stored, "still inside the window");
        w.record(1100);
        assert_eq!(w.seen(200), Seen::Stored);
        assert_eq!(w.seen(6), Seen::BeforeWindow { high: 1100 });
        assert_eq!(w.seen(76), Seen::New, "exactly WINDOW below");
        assert_eq!(w.seen(75), Seen::BeforeWindow { high: 1100 });
        // shifts by whole words and by parts of one
        for step in [64, 1, 63, 65, 128, 1023] {
            let mut w = Watermark::first(10);
            w.record(9);
            w.record(10 + step);
            assert_eq!(w.seen(9), Seen::Stored, "{step}");
            assert_eq!(w.seen(10), Seen::Stored, "{step}");
            assert_eq!(w.seen(8), if step + 2 > WINDOW { Seen::BeforeWindow { high: 10 + step } } else { Seen::New });
        }
    }

    #[test]
    fn legacy_records_count_everything_below_as_stored() {
        let marks = Watermarks::from_json(br#"{"a": 5000}"#).expect("legacy");
        assert_eq!(marks.check("a", 5000, false), Admission::Duplicate);
        assert_eq!(marks.check("a", 4993, false), Admission::Duplicate);
        assert_eq!(marks.check("a", 5001, false), Admission::Store);
        assert!(matches!(marks.check("a", 5000 - WINDOW - 1, false), Admission::Refuse(_)));
        let again = Watermarks::from_json(&marks.to_json()).expect("round trip");
        assert_eq!(again, marks);
        let v2 = Watermarks::from_json(br#"{"v": 2, "actors": {"a": [70, 5]}, "pruned": 4}"#).expect("version 2");
        assert_eq!(
            (v2.check("a", 69, false), v2.check("a", 68, false), v2.check("a", 67, false)),
            (Admission::Duplicate, Admission::Store, Admission::Duplicate)
        );
        assert_eq!(v2.pruned, 4);
        let empty = Watermarks { actors: BTreeMap::new(), pruned: 2 };
        assert_eq!(Watermarks::from_json(&empty.to_json()).expect("no actors"), empty);
        assert!(Watermarks::from_json(b"{not json").is_err());
    }

    #[test]
    fn retries_from_unknown_actors_are_refused_once_any_actor_was_forgotten() {
        let mut marks = Watermarks::new();
        assert_eq!(marks.check("new", 7, true), Admission::Store, "nothing forgotten yet");
        marks.pruned = 1;
        assert_eq!(marks.check("new", 7, false), Admission::Store, "a first attempt is stored");
        let Admission::Refuse(e) = marks.check("new", 7, true) else { panic!("a retry is refused") };
        assert!(e.contains("InsertRequest.retry") && e.contains("'new'"), "{e}");
    }

    proptest! {
        /// Against a set of stored sequences: never a duplicate that was not stored, never
        /// "new" for one that was, "before the window" only below it.
        #[test]
        fn agrees_with_a_set(ops in proptest::collection::vec(1u64..3000, 1..400)) {
            let mut w: Option<Watermark> = None;
            let mut stored = std::collections::BTreeSet::new();
            for seq in ops {
                let seen = w.map_or(Seen::New, |w| w.seen(seq));
                let high = *stored.iter().next_back().unwrap_or(&0);
                match seen {
                    Seen::Stored => prop_assert!(stored.contains(&seq)),
                    Seen::New => {
                        prop_assert!(!stored.contains(&seq));
                        stored.insert(seq);
                        match w.as_mut() {
                            Some(w) => w.record(seq),
                            None => w = Some(Watermark::first(seq)),
                        }
                    }
                    Seen::BeforeWindow { high: h } => {
                        prop_assert_eq!(h, high);
                        prop_assert!(seq + WINDOW < high);
                    }
                }
            }
            // merging with itself and with a copy of part of it changes nothing it knows
            if let Some(w) = w {
                let mut m = w;
                m.merge(&w);
                prop_assert_eq!(m, w);
                let mut older = Watermark::first(w.high / 2 + 1);
                older.record(w.high / 3 + 1);
                let mut merged = w;
                merged.merge(&older);
                let mut by_records = Watermark::first(w.high.max(older.high));
                for s in w.stored().chain(older.stored()) {
                    by_records.record(s);
                }
                prop_assert_eq!(merged, by_records);
                let known: Vec<u64> = w.stored().collect();
                for s in known {
                    prop_assert!(stored.contains(&s));
                }
                let mut marks = Watermarks::new();
                marks.actors.insert("a".into(), w);
                prop_assert_eq!(Watermarks::from_json(&marks.to_json()).expect("round trip"), marks);
            }
        }
    }
}
