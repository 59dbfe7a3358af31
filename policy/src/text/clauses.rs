//! The `clauses` encoder (opt-in, beyond the seed paper): an instruction is cut into its
//! clauses and each is embedded by an inner encoder; the vector is the clause vectors
//! concatenated in order, `K` slots (zeros for missing clauses; the clauses past the
//! `K`th share the last slot, embedded together). So the vector says which part of the
//! instruction comes first, which a single sentence vector mostly does not: with the
//! default whole-instruction vector, shuffling an instruction's clauses (all but the last)
//! costs the embedded policy only 1.4 to 3.2 points of SR (`docs/design.md`, "Text
//! encoders").
//!
//! Clauses end at `.`, `!`, `?`, `;` and `,`, and before the words `then` and `and`. A
//! clause shared by several instructions is embedded once.

use std::collections::HashMap;

use super::TextEncoder;
use crate::error::Result;

/// Identity prefix of the encoder (`clauses<K>-<inner identity>`).
pub const PREFIX: &str = "clauses";

/// Clause-wise encoder over an inner encoder.
pub struct ClauseEncoder {
    inner: Box<dyn TextEncoder>,
    slots: usize,
}

impl ClauseEncoder {
    /// `slots` clause slots (at least 1) over `inner`.
    pub fn new(inner: Box<dyn TextEncoder>, slots: usize) -> Self {
        Self { inner, slots: slots.max(1) }
    }

    /// Splits an identity `clauses<K>-<inner>` into `K` and the inner identity.
    pub fn parse_identity(identity: &str) -> Option<(usize, &str)> {
        let rest = identity.strip_prefix(PREFIX)?;
        let (k, inner) = rest.split_once('-')?;
        let k: usize = k.parse().ok()?;
        (k > 0 && !inner.is_empty()).then_some((k, inner))
    }
}

/// The clauses of an instruction, in order, at most `slots` (the rest joined into the
/// last).
pub fn clauses(text: &str, slots: usize) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut current: Vec<&str> = Vec::new();
    let mut flush = |current: &mut Vec<&str>| {
        if !current.is_empty() {
            out.push(current.join(" "));
            current.clear();
        }
    };
    for raw in text.split_whitespace() {
        let word = raw.trim_end_matches(['.', '!', '?', ';', ',']);
        let lower = word.to_lowercase();
        if lower == "then" || lower == "and" {
            flush(&mut current);
            continue;
        }
        if !word.is_empty() {
            current.push(word);
        }
        if word.len() < raw.len() {
            flush(&mut current);
        }
    }
    flush(&mut current);
    let slots = slots.max(1);
    if out.len() > slots {
        let tail = out.split_off(slots - 1).join(" ");
        out.push(tail);
    }
    out
}

impl TextEncoder for ClauseEncoder {
    fn identity(&self) -> String {
        format!("{PREFIX}{}-{}", self.slots, self.inner.identity())
    }

    fn dim(&self) -> usize {
        self.slots * self.inner.dim()
    }

    fn embed(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        let split: Vec<Vec<String>> = texts.iter().map(|t| clauses(t, self.slots)).collect();
        // instructions share most of their clauses ("turn left"): each is embedded once
        let mut index: HashMap<&str, usize> = HashMap::new();
        let mut unique: Vec<&str> = Vec::new();
        for clause in split.iter().flatten() {
            index.entry(clause.as_str()).or_insert_with(|| {
                unique.push(clause.as_str());
                unique.len() - 1
            });
        }
        let vectors = self.inner.embed(&unique)?;
        let d = self.inner.dim();
        Ok(split
            .iter()
            .map(|parts| {
                let mut out = vec![0f32; self.slots * d];
                for (slot, clause) in out.chunks_mut(d).zip(parts) {
                    slot.copy_from_slice(&vectors[index[clause.as_str()]]);
                }
                out
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::text::hash::HashEncoder;

    #[test]
    fn instructions_split_into_ordered_clauses() {
        assert_eq!(
            clauses("Turn left, then exit the office. Go past the sofa and stop by the bed.", 8),
            ["Turn left", "exit the office", "Go past the sofa", "stop by the bed"]
        );
        assert_eq!(clauses("a. b. c. d", 2), ["a", "b c d"]);
        assert!(clauses("  , . ", 3).is_empty());
    }

    #[test]
    fn slots_hold_clause_vectors_in_order() {
        let inner = HashEncoder::new(16);
        let enc = ClauseEncoder::new(Box::new(inner.clone()), 3);
        assert_eq!((enc.dim(), enc.identity()), (48, "clauses3-hash-16".to_string()));
        let v = enc.embed(&["Go left. Go right.", "Go right, then go left"]).expect("embeds");
        let (left, right) = (inner.embed_one("Go left"), inner.embed_one("Go right"));
        assert_eq!(&v[0][..16], left.as_slice());
        assert_eq!(&v[0][16..32], right.as_slice());
        assert!(v[0][32..].iter().all(|&x| x == 0.0), "a missing clause is zeros");
        // the same words in the other order give another vector
        assert_eq!(&v[1][..16], right.as_slice());
        assert_ne!(v[0], v[1]);
        assert_eq!(ClauseEncoder::parse_identity("clauses3-hash-16"), Some((3, "hash-16")));
        assert_eq!(ClauseEncoder::parse_identity("clauses0-hash-16"), None);
        assert_eq!(ClauseEncoder::parse_identity("minilm-384"), None);
    }
}
