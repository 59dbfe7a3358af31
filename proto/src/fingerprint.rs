//! FNV-1a, a small stable (platform- and version-independent) hash for fingerprints of
//! data, cache keys and seeds. Not for security.

/// Incremental 64-bit FNV-1a.
#[derive(Debug, Clone, Copy)]
pub struct Fnv1a(u64);

impl Default for Fnv1a {
    fn default() -> Self {
        Self(0xCBF2_9CE4_8422_2325)
    }
}

impl Fnv1a {
    /// A hasher starting from the standard offset basis.
    pub fn new() -> Self {
        Self::default()
    }

    /// A hasher whose state is mixed with `seed` first.
    pub fn seeded(seed: u64) -> Self {
        let mut h = Self::new();
        h.update(&seed.to_le_bytes());
        h
    }

    /// Feeds bytes.
    pub fn update(&mut self, bytes: &[u8]) -> &mut Self {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01B3);
        }
        self
    }

    /// Feeds a field: its bytes, then a separator, so ("ab", "c") and ("a", "bc") differ.
    pub fn field(&mut self, bytes: &[u8]) -> &mut Self {
        self.update(bytes).update(&[0xFF])
    }

    /// The hash so far.
    pub fn finish(&self) -> u64 {
        self.0
    }
}

/// FNV-1a of a byte string.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    Fnv1a::new().update(bytes).finish()
}
