//! Frozen instruction encoders. Every encoder maps a batch of texts to fixed-width vectors
//! and names itself with an identity string (encoder, model, width) that caches and
//! checkpoints record, so embeddings made by one encoder are never mixed with another's.
//!
//! - [`minilm`]: sentence-BERT (all-MiniLM-L6-v2) in libtorch, reading a
//!   sentence-transformers model directory;
//! - [`hash`]: weight-free hashed bag of words and bigrams, for tests and for users without
//!   the model;
//! - [`precomputed`]: vectors looked up by instr_id from a file made elsewhere;
//! - [`clauses`]: any of them applied clause by clause, the clause vectors concatenated in
//!   order (opt-in, beyond the seed paper's single sentence vector).

pub mod cache;
pub mod clauses;
pub mod hash;
pub mod minilm;
pub mod precomputed;

use crate::error::Result;

/// A frozen text encoder.
pub trait TextEncoder: Send {
    /// Identity recorded with cached embeddings and checkpoints, e.g. `hash-384`.
    fn identity(&self) -> String;
    /// Output width.
    fn dim(&self) -> usize;
    /// Embeds a batch of texts.
    fn embed(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>>;
}

/// Scales a vector to unit L2 norm (a zero vector stays zero).
pub fn l2_normalize(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        for x in v.iter_mut() {
            *x /= norm;
        }
    }
}

/// Cosine similarity of two vectors (0 when either is zero).
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| f64::from(*x) * f64::from(*y)).sum();
    let na: f64 = a.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    if na == 0.0 || nb == 0.0 {
        0.0
    } else {
        dot / (na * nb)
    }
}
