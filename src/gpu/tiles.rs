//! The tile shapes of the GPU kernels: the GEMM tile `(TM, TN, BK)` of `gemm.wgsl` per shape
//! class and the attention tile `(QB, KT, DHS)` of `attention.wgsl` per head-width class, the
//! sets they are measured from, and [`Tiles`], one adapter's choice (made and cached by
//! [`super::tune`]). Every choice gives the same numbers; only speed depends on it.

use crate::error::Error;

/// A GEMM tile `(TM, TN, BK)`: `TN x TM` invocations, each an 8 x 8 output block, so the
/// workgroup covers `8 TM` rows and `8 TN` columns, `BK` values of k per stage.
pub type GemmTile = (u32, u32, u32);

/// The measured set of GEMM tiles (the first is the fixed default, chosen on lavapipe). Each
/// fits `gemm.wgsl`'s workgroup arrays (`8 TM BK` and `8 TN BK` at most 2048) and has `BK` a
/// multiple of 4 (the vec4 loads).
pub const GEMM_CANDIDATES: [GemmTile; 8] =
    [(8, 8, 16), (8, 8, 32), (16, 8, 16), (8, 16, 16), (16, 16, 8), (16, 16, 16), (4, 8, 32), (8, 4, 32)];

/// The fixed default GEMM tile (`--no-tune`).
pub const DEFAULT_GEMM: GemmTile = GEMM_CANDIDATES[0];

/// Upper bounds of the GEMM shape classes, for the output width n and the depth k alike.
const GEMM_BOUNDS: [usize; 3] = [64, 256, usize::MAX];

/// Number of GEMM shape classes (n class x k class).
pub const GEMM_CLASSES: usize = 9;

/// The head-width classes of `attention.wgsl` (its `DHS`): a head of width `dh` takes the
/// smallest class at least `dh`. The widest head the kernel takes is the last.
pub const HEAD_CLASSES: [u32; 4] = [32, 64, 128, 256];

/// The widest attention head of the GPU engine.
pub const MAX_HEAD: usize = 256;

/// `attention.wgsl`'s fixed workgroup arrays: `QB * DHS` and `KT * DHS` at most this, and
/// `QB * KT` at most [`ATT_SC`].
const ATT_TILE: u32 = 1024;
const ATT_SC: u32 = 512;

/// An attention tile `(QB, KT, DHS)`: queries per workgroup, keys per stage, head stride.
pub type AttentionTile = (u32, u32, u32);

/// The key tile of a head-width class (fixed: it groups the online softmax, so it is part of
/// the result; 16 for heads up to 64 wide, as before tuning existed).
pub fn attention_kt(dhs: u32) -> u32 {
    (ATT_TILE / dhs).min(16)
}

/// The measured query blocks of head-width class `dhs` (the first is the fixed default).
pub fn attention_candidates(dhs: u32) -> Vec<u32> {
    let kt = attention_kt(dhs);
    let most = (ATT_TILE / dhs).min(ATT_SC / kt).min(32);
    let default = most.min(16);
    let mut v = vec![default];
    v.extend([32, 16, 8, 4, 2].into_iter().filter(|&q| q <= most && q != default));
    v
}

/// The tile choice of one adapter: one GEMM tile per shape class, one attention query block per
/// head-width class. [`Tiles::default`] is the fixed choice of `--no-tune`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tiles {
    /// Indexed by [`gemm_class`].
    pub gemm: [GemmTile; GEMM_CLASSES],
    /// Indexed like [`HEAD_CLASSES`].
    pub attention_qb: [u32; 4],
}

impl Default for Tiles {
    fn default() -> Self {
        let mut attention_qb = [0; 4];
        for (q, &dhs) in attention_qb.iter_mut().zip(&HEAD_CLASSES) {
            *q = attention_candidates(dhs)[0];
        }
        Self { gemm: [DEFAULT_GEMM; GEMM_CLASSES], attention_qb }
    }
}

fn bucket(len: usize) -> usize {
    GEMM_BOUNDS.iter().position(|&b| len <= b).unwrap_or(GEMM_BOUNDS.len() - 1)
}

/// The shape class of a GEMM with output width `n` and depth `k`.
pub fn gemm_class(n: usize, k: usize) -> usize {
    3 * bucket(n) + bucket(k)
}

/// A class's name, as the cache file and `dmc devices` write it.
pub fn gemm_class_name(c: usize) -> String {
    let b = |i: usize| match GEMM_BOUNDS[i] {
        usize::MAX => format!(">{}", GEMM_BOUNDS[i - 1]),
        v => format!("<={v}"),
    };
    format!("gemm n{} k{}", b(c / 3), b(c % 3))
}

/// The head-width class index of a head `dh` wide (`None` above [`MAX_HEAD`]).
pub fn head_class(dh: usize) -> Option<usize> {
    HEAD_CLASSES.iter().position(|&c| dh <= c as usize)
}

pub(super) fn head_class_name(i: usize) -> String {
    format!("attention dh<={}", HEAD_CLASSES[i])
}

/// The smallest `t` of 1, 2, 4, 8, 16 with `8 t >= len`: a tile side that wastes little of a short
/// or narrow output.
fn side_cap(len: usize) -> u32 {
    match len {
        0..=8 => 1,
        9..=16 => 2,
        17..=32 => 4,
        33..=64 => 8,
        _ => 16,
    }
}

impl Tiles {
    /// The tile of an `m x n` GEMM of depth `k`: its class's choice, narrowed to a short or
    /// narrow output (and back to the default where the narrower grid would exceed the dispatch
    /// limit). Any of these gives the same numbers.
    pub fn gemm_tile(&self, m: usize, n: usize, k: usize) -> GemmTile {
        let (tm, tn, bk) = self.gemm[gemm_class(n, k)];
        let t = (tm.min(side_cap(m)), tn.min(side_cap(n)), bk);
        if m.div_ceil(8 * t.0 as usize) > 65535 {
            let (tm, tn, bk) = DEFAULT_GEMM;
            return (tm.min(side_cap(m)), tn.min(side_cap(n)), bk);
        }
        t
    }

    /// The attention tile `(QB, KT, DHS)` of heads `dh` wide (at most [`MAX_HEAD`]).
    pub fn attention_tile(&self, dh: usize) -> AttentionTile {
        let c = head_class(dh).unwrap_or(HEAD_CLASSES.len() - 1);
        let dhs = HEAD_CLASSES[c];
        (self.attention_qb[c], attention_kt(dhs), dhs)
    }
}

/// Whether a GEMM tile fits the adapter's workgroup limits.
pub fn gemm_fits(l: &wgpu::Limits, (tm, tn, _): GemmTile) -> bool {
    tm * tn <= l.max_compute_invocations_per_workgroup
        && tn <= l.max_compute_workgroup_size_x
        && tm <= l.max_compute_workgroup_size_y
}

/// An error for a head wider than the kernel takes.
pub fn head_error(dh: usize) -> Error {
    Error::Gpu(format!("attention heads of width {dh} exceed the GPU kernel's {MAX_HEAD}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidates_fit_the_kernels_arrays() {
        for (tm, tn, bk) in GEMM_CANDIDATES {
            assert!(8 * tm * bk <= 2048 && 8 * tn * bk <= 2048 && bk % 4 == 0, "{tm} {tn} {bk}");
        }
        for dhs in HEAD_CLASSES {
            let kt = attention_kt(dhs);
            for qb in attention_candidates(dhs) {
                assert!(
                    qb * dhs <= ATT_TILE && kt * dhs <= ATT_TILE && qb * kt <= ATT_SC && qb <= 32,
                    "{qb} {kt} {dhs}"
                );
            }
        }
        let d = Tiles::default();
        assert_eq!(d.attention_tile(16), (16, 16, 32));
        assert_eq!(d.attention_tile(64), (16, 16, 64));
        assert_eq!(d.attention_tile(65), (8, 8, 128));
        assert_eq!(d.attention_tile(256), (4, 4, 256));
        assert_eq!(head_class(257), None);
    }

    #[test]
    fn the_default_matches_the_old_rule() {
        let old = |m: usize, n: usize| {
            let side = |len: usize| match len {
                0..=8 => 1,
                9..=16 => 2,
                17..=32 => 4,
                _ => 8,
            };
            (side(m), side(n), 16)
        };
        let t = Tiles::default();
        for m in [1, 7, 8, 9, 16, 17, 33, 64, 65, 1000, 4_000_000] {
            for n in [1, 2, 9, 31, 64, 100, 640] {
                assert_eq!(t.gemm_tile(m, n, 128), old(m, n), "{m} {n}");
            }
        }
        // a narrow tuned tile whose grid would be too tall falls back to the default
        let narrow = Tiles { gemm: [(4, 8, 32); GEMM_CLASSES], ..Tiles::default() };
        assert_eq!(narrow.gemm_tile(65535 * 64, 128, 128), (8, 8, 16));
        assert_eq!(narrow.gemm_tile(1000, 128, 128), (4, 8, 32));
    }

    #[test]
    fn classes_and_names() {
        assert_eq!(gemm_class(64, 64), 0);
        assert_eq!(gemm_class(65, 64), 3);
        assert_eq!(gemm_class(1024, 300), 8);
        assert_eq!(gemm_class_name(0), "gemm n<=64 k<=64");
        assert_eq!(gemm_class_name(5), "gemm n<=256 k>256");
    }
}
