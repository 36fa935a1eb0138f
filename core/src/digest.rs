//! Golden digests: a 64-bit FNV-1a hash over the exact bits of f32 buffers, used to prove that the
//! same scene gives the same bits on 1 or N threads, natively and in wasm.

/// Incremental FNV-1a (64-bit) hasher over bytes.
#[derive(Clone, Copy, Debug)]
pub struct Fnv64(u64);

impl Default for Fnv64 {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv64 {
    /// Feed raw bytes.
    pub fn bytes(&mut self, data: &[u8]) -> &mut Self {
        for &b in data {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
        self
    }

    /// Feed the little-endian bits of f32 values (so `-0.0` and `0.0` differ, as bits do).
    pub fn f32s(&mut self, data: &[f32]) -> &mut Self {
        for v in data {
            self.bytes(&v.to_bits().to_le_bytes());
        }
        self
    }

    /// Feed u32 values, little-endian.
    pub fn u32s(&mut self, data: &[u32]) -> &mut Self {
        for v in data {
            self.bytes(&v.to_le_bytes());
        }
        self
    }

    /// The digest so far.
    pub fn finish(&self) -> u64 {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_known_vectors() {
        // Reference values of 64-bit FNV-1a.
        assert_eq!(Fnv64::default().bytes(b"").finish(), 0xcbf2_9ce4_8422_2325);
        assert_eq!(Fnv64::default().bytes(b"a").finish(), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(Fnv64::default().bytes(b"foobar").finish(), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn distinguishes_signed_zero() {
        assert_ne!(Fnv64::default().f32s(&[0.0]).finish(), Fnv64::default().f32s(&[-0.0]).finish());
    }
}
