//! Counter-based Philox4x32-10 noise, the uniform map and Box–Muller (docs/method.md, "Determinism").
//!
//! Every random number dmc uses is a pure function of `(seed, counter)`, so a trajectory's
//! output depends only on the seed and its global index n, never on batching, threads,
//! shards or backend. The WGSL twin lives in `kernels/philox.wgsl`.

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// Stream id of the prior draw x_T (docs/method.md, "Determinism").
pub const STREAM_PRIOR: u32 = 0;
/// Stream id of mixture mode draws (docs/method.md, "Determinism").
pub const STREAM_MODE: u32 = 0xffff_ffff;

#[inline(always)]
fn mulhilo(a: u32, b: u32) -> (u32, u32) {
    let p = (a as u64) * (b as u64);
    ((p >> 32) as u32, p as u32)
}

/// Philox4x32 with 10 rounds: `key = [k0, k1]`, `ctr = [c0, c1, c2, c3]`.
#[inline]
pub fn philox4x32_10(key: [u32; 2], ctr: [u32; 4]) -> [u32; 4] {
    let mut c = ctr;
    let mut k = key;
    for round in 0..10 {
        if round > 0 {
            k[0] = k[0].wrapping_add(W0);
            k[1] = k[1].wrapping_add(W1);
        }
        let (hi0, lo0) = mulhilo(M0, c[0]);
        let (hi1, lo1) = mulhilo(M1, c[2]);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
    }
    c
}

/// The key of a 64-bit seed: `[seed_lo, seed_hi]`.
#[inline]
pub fn seed_key(seed: u64) -> [u32; 2] {
    [seed as u32, (seed >> 32) as u32]
}

/// The counter `[q, stream, n_lo, n_hi]` of block q of trajectory n in a stream.
#[inline]
pub fn counter(q: u32, stream: u32, n: u64) -> [u32; 4] {
    [q, stream, n as u32, (n >> 32) as u32]
}

/// A 32-bit word to a uniform strictly inside (0,1): `((x >> 8) + 0.5) / 2^24`, exact in f64.
#[inline]
pub fn uniform(x: u32) -> f64 {
    ((x >> 8) as f64 + 0.5) * (1.0 / 16_777_216.0)
}

/// Box–Muller: uniforms (u0, u1) to two standard normals `(r cos 2 pi u1, r sin 2 pi u1)`.
#[inline]
pub fn box_muller(u0: f64, u1: f64) -> (f64, f64) {
    let r = (-2.0 * u0.ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * u1).sin_cos();
    (r * c, r * s)
}

/// Four standard normals, elements 4q..4q+3 of trajectory n in `stream`.
#[inline]
pub fn normals4(key: [u32; 2], q: u32, stream: u32, n: u64) -> [f64; 4] {
    let w = philox4x32_10(key, counter(q, stream, n));
    let (a, b) = box_muller(uniform(w[0]), uniform(w[1]));
    let (c, d) = box_muller(uniform(w[2]), uniform(w[3]));
    [a, b, c, d]
}

/// Fill `out` with the first `out.len()` standard normals of trajectory n in `stream`.
pub fn fill_normals<F: num_traits::Float>(key: [u32; 2], stream: u32, n: u64, out: &mut [F]) {
    for (q, chunk) in out.chunks_mut(4).enumerate() {
        let z = normals4(key, q as u32, stream, n);
        for (o, v) in chunk.iter_mut().zip(z) {
            *o = F::from(v).unwrap();
        }
    }
}

/// The uniform used for trajectory n's mixture mode draw (stream `0xffffffff`, q = 0, word 0).
#[inline]
pub fn mode_uniform(key: [u32; 2], n: u64) -> f64 {
    uniform(philox4x32_10(key, counter(0, STREAM_MODE, n))[0])
}

/// A small seeded source of uniforms for non-trajectory uses (weight init, spread maps):
/// Philox on its own stream space, `counter = [i, tag, j_lo, j_hi]`.
#[derive(Clone, Debug)]
pub struct PhiloxStream {
    key: [u32; 2],
    tag: u32,
    block: u64,
    buf: [u32; 4],
    pos: usize,
}

impl PhiloxStream {
    /// A stream of words for `seed` under a purpose `tag` (distinct tags never overlap).
    pub fn new(seed: u64, tag: u32) -> Self {
        Self { key: seed_key(seed), tag, block: 0, buf: [0; 4], pos: 4 }
    }

    /// The next 32-bit word.
    pub fn next_u32(&mut self) -> u32 {
        if self.pos == 4 {
            self.buf = philox4x32_10(
                self.key,
                [self.block as u32, self.tag, (self.block >> 32) as u32, 0x5eed_0000],
            );
            self.block += 1;
            self.pos = 0;
        }
        self.pos += 1;
        self.buf[self.pos - 1]
    }

    /// A uniform strictly inside (0,1).
    pub fn uniform(&mut self) -> f64 {
        uniform(self.next_u32())
    }

    /// An index in `0..n` (`n >= 1`) from one uniform: `floor(u n)`, clamped to `n - 1`.
    pub fn index(&mut self, n: usize) -> usize {
        ((self.uniform() * n as f64) as usize).min(n - 1)
    }

    /// A standard normal (Box–Muller on two fresh uniforms; the sine half is discarded).
    pub fn normal(&mut self) -> f64 {
        let u0 = self.uniform();
        let u1 = self.uniform();
        box_muller(u0, u1).0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_answers() {
        assert_eq!(philox4x32_10([0, 0], [0; 4]), [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]);
        assert_eq!(philox4x32_10([!0, !0], [!0; 4]), [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]);
        assert_eq!(
            philox4x32_10([0xa4093822, 0x299f31d0], [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344]),
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
        );
    }

    #[test]
    fn uniforms_strictly_inside() {
        assert!(uniform(0) > 0.0 && uniform(u32::MAX) < 1.0);
        assert_eq!(uniform(0), 0.5 / 16_777_216.0);
        assert_eq!(uniform(u32::MAX), 1.0 - 0.5 / 16_777_216.0);
    }

    #[test]
    fn normals_are_standard_and_uncorrelated() {
        let key = seed_key(0x1234_5678_9abc_def0);
        let m = 200_000usize;
        // element pairs (0,1), (1,2), (0,5), streams (1 vs 2), trajectories (n vs n+1)
        let (mut s, mut ss) = (0.0, 0.0);
        let mut cross = [0.0f64; 5];
        for n in 0..m as u64 {
            let a = normals4(key, 0, 1, n);
            let b = normals4(key, 1, 1, n);
            let c = normals4(key, 0, 2, n);
            let d = normals4(key, 0, 1, n + 1_000_000);
            s += a[0];
            ss += a[0] * a[0];
            cross[0] += a[0] * a[1];
            cross[1] += a[1] * a[2];
            cross[2] += a[0] * b[1];
            cross[3] += a[0] * c[0];
            cross[4] += a[0] * d[0];
        }
        let mf = m as f64;
        let mean = s / mf;
        let var = ss / mf - mean * mean;
        let se = 1.0 / mf.sqrt();
        assert!(mean.abs() < 5.0 * se, "mean {mean}");
        assert!((var - 1.0).abs() < 5.0 * (2.0f64).sqrt() * se, "var {var}");
        for (i, c) in cross.iter().enumerate() {
            assert!((c / mf).abs() < 5.0 * se, "correlation {i}: {}", c / mf);
        }
    }
}
