//! The `hash` encoder: a deterministic, weight-free embedding. Lower-cased alphanumeric
//! words and word bigrams are hashed (FNV-1a) into `dim` signed buckets, then the vector is
//! L2-normalised. Texts sharing words get similar vectors, which is enough for tests and
//! for the embedded environment without the sentence-BERT model.

use super::{l2_normalize, TextEncoder};
use crate::error::Result;
use vlngpt_common::fingerprint::fnv1a;

/// Hashed bag-of-words encoder.
#[derive(Debug, Clone)]
pub struct HashEncoder {
    dim: usize,
}

impl HashEncoder {
    /// An encoder of width `dim` (at least 1).
    pub fn new(dim: usize) -> Self {
        Self { dim: dim.max(1) }
    }

    fn add(&self, out: &mut [f32], token: &str, weight: f32) {
        let h = fnv1a(token.as_bytes());
        let bucket = (h % self.dim as u64) as usize;
        let sign = if (h >> 63) & 1 == 1 { -1.0 } else { 1.0 };
        out[bucket] += sign * weight;
    }

    /// Embeds one text.
    pub fn embed_one(&self, text: &str) -> Vec<f32> {
        let lower = text.to_lowercase();
        let words: Vec<&str> = lower.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).collect();
        let mut out = vec![0f32; self.dim];
        for w in &words {
            self.add(&mut out, w, 1.0);
        }
        for pair in words.windows(2) {
            self.add(&mut out, &format!("{} {}", pair[0], pair[1]), 0.5);
        }
        l2_normalize(&mut out);
        out
    }
}

impl TextEncoder for HashEncoder {
    fn identity(&self) -> String {
        format!("hash-{}", self.dim)
    }

    fn dim(&self) -> usize {
        self.dim
    }

    fn embed(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        Ok(texts.iter().map(|t| self.embed_one(t)).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::text::cosine;

    #[test]
    fn deterministic_normalised_and_word_sensitive() {
        let e = HashEncoder::new(64);
        let a = e.embed_one("Walk into the kitchen and stop by the stove");
        assert_eq!(a, e.embed_one("walk into the KITCHEN, and stop by the stove!"));
        let norm: f32 = a.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
        let near = e.embed_one("Walk into the kitchen and stop by the sink");
        let far = e.embed_one("Climb the stairs to the gym");
        assert!(cosine(&a, &near) > cosine(&a, &far));
        assert!(e.embed_one("").iter().all(|&x| x == 0.0));
    }
}
