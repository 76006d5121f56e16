//! Stable 64-bit content hashing for cache keys and run manifests: FNV-1a over bytes, and
//! 64-bit words folded in one multiply-xorshift step (a bijection of the state per word, so
//! sequences differing in one word always differ; much faster than eight byte steps).
//!
//! std's `RandomState` differs per process, so cache keys and manifest hashes would not be
//! comparable across runs or machines; these depend only on the values fed, in order.

const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const PRIME: u64 = 0x0000_0100_0000_01b3;

/// FNV-1a hasher whose output depends only on the bytes fed, in order.
#[derive(Clone, Copy, Debug)]
pub struct StableHasher(u64);

impl Default for StableHasher {
    fn default() -> Self {
        Self(OFFSET)
    }
}

impl StableHasher {
    /// A hasher in its initial state.
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds raw bytes.
    pub fn bytes(&mut self, bytes: &[u8]) -> &mut Self {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(PRIME);
        }
        self
    }

    /// Feeds one 64-bit word.
    pub fn u64(&mut self, v: u64) -> &mut Self {
        let x = (self.0 ^ v).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        self.0 = x ^ (x >> 29);
        self
    }

    /// Feeds a string with its length, so that `("ab","c")` and `("a","bc")` differ.
    pub fn str(&mut self, s: &str) -> &mut Self {
        self.u64(s.len() as u64).bytes(s.as_bytes())
    }

    /// Feeds an f64 by its bit pattern, with -0.0 folded onto 0.0 and all NaNs onto one.
    pub fn f64(&mut self, v: f64) -> &mut Self {
        let v = if v == 0.0 {
            0.0
        } else if v.is_nan() {
            f64::NAN
        } else {
            v
        };
        self.u64(v.to_bits())
    }

    /// The hash of everything fed so far.
    pub fn finish(&self) -> u64 {
        self.0
    }
}

/// Hash of a string on its own.
pub fn hash_str(s: &str) -> u64 {
    StableHasher::new().str(s).finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_reference_vectors() {
        // Published FNV-1a 64 test vectors.
        assert_eq!(StableHasher::new().finish(), 0xcbf29ce484222325);
        assert_eq!(StableHasher::new().bytes(b"a").finish(), 0xaf63dc4c8601ec8c);
        assert_eq!(
            StableHasher::new().bytes(b"foobar").finish(),
            0x85944171f73967e8
        );
    }

    #[test]
    fn words_are_mixed_and_order_matters() {
        let h = |a: u64, b: u64| StableHasher::new().u64(a).u64(b).finish();
        assert_ne!(h(1, 2), h(2, 1));
        assert_ne!(h(1 << 63, 0), h(0, 0), "high bits reach the hash");
        // Pinned value: a change of the function changes every manifest hash.
        assert_eq!(h(1, 2), 0xf1a3_6834_364e_0304);
    }

    #[test]
    fn length_prefix_separates_strings() {
        let ab_c = StableHasher::new().str("ab").str("c").finish();
        let a_bc = StableHasher::new().str("a").str("bc").finish();
        assert_ne!(ab_c, a_bc);
    }
}
