//! Per-adapter tile shapes: the GEMM tile `(TM, TN, BK)` of `gemm.wgsl` per shape class and the
//! attention query block `QB` of `attention.wgsl` per head-width class, chosen at first use
//! from a small measured set ([`GEMM_CANDIDATES`], [`attention_candidates`]) and cached by
//! adapter, driver and class in the user's cache directory ([`cache_path`]).
//!
//! Every choice is *bit-neutral*: a GEMM output's products are accumulated in k order whatever
//! the tile, and an attention query's arithmetic is its own whatever the query block (the key
//! tile `KT`, which groups the online softmax, is fixed per head-width class and never tuned).
//! So tuning changes speed only; `tests/it/parity/tiles.rs` checks every tile of the set against
//! the CPU engine and against the fixed default.

mod cache;

use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use crate::error::{Error, Result};

use self::cache::{from_cache, load_cache, save_cache, CacheEntry, CacheFile, CACHE_FORMAT};
use super::buffer::GBuf;
use super::context::GpuContext;
use super::ops::{AttentionParams, GemmParams};
use super::recorder::{BindCache, Recorder};

pub use self::cache::{adapter_key, cache_path, cached};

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

fn head_class_name(i: usize) -> String {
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

/// How [`choose`] picks the tiles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TunePolicy {
    /// The fixed default (`--no-tune`): no measurement, no cache.
    Fixed,
    /// The cached choice; classes the cache lacks are measured (and stored) on a real GPU and
    /// take the default on a software adapter (tuning lavapipe measures a CPU; the default was
    /// chosen on it).
    Auto,
    /// Measure every class again and store the result (`dmc devices --tune`).
    Measure,
}

/// Where one class's tile came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TileSource {
    /// The fixed default.
    Default,
    /// Read from the cache file.
    Cached,
    /// Measured in this process.
    Measured,
}

/// One class's choice, for `dmc devices` and `-v`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TileReport {
    /// `gemm n<=64 k<=256`, `attention dh<=64`, ...
    pub class: String,
    /// GEMM `[TM, TN, BK]`; attention `[QB, KT, DHS]`.
    pub tile: Vec<u32>,
    /// Where the tile came from.
    pub source: TileSource,
    /// The chosen tile's measured time per call at the class's test shape (ms), when measured
    /// (now or when cached).
    pub ms: Option<f64>,
    /// Every candidate measured now: `(tile, ms)`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub candidates: Vec<(Vec<u32>, f64)>,
}

/// The tiles of one adapter and how they were chosen.
#[derive(Clone, Debug, Default)]
pub struct Tuned {
    /// The chosen tiles of every class.
    pub tiles: Tiles,
    /// One report per class, for `dmc devices` and `-v`.
    pub reports: Vec<TileReport>,
    /// Problems with the cache (unreadable, unwritable): one line each, for stderr.
    pub warnings: Vec<String>,
}

/// The tiles of `ctx`'s adapter under `policy`: the cache read, missing (or, with
/// [`TunePolicy::Measure`], all) classes measured, the cache rewritten when anything was
/// measured. A cache that cannot be read or written, or a class whose measurement fails, is a
/// warning, never an error.
pub fn choose(ctx: &Arc<GpuContext>, policy: TunePolicy) -> Result<Tuned> {
    if policy == TunePolicy::Fixed {
        let mut t = from_cache(&CacheFile::default(), "", &mut Vec::new());
        t.tiles = Tiles::default();
        return Ok(t);
    }
    let mut warnings = Vec::new();
    let path = cache_path();
    let mut cache = path.as_deref().map(|p| load_cache(p, &mut warnings)).unwrap_or_default();
    let key = adapter_key(&ctx.adapter);
    let mut tuned = from_cache(&cache, &key, &mut warnings);
    let measure_missing = policy == TunePolicy::Measure || ctx.adapter.is_real_gpu;
    let mut measured = false;
    let real = ctx.adapter.is_real_gpu;
    for c in 0..GEMM_CLASSES {
        let r = &mut tuned.reports[c];
        if !(policy == TunePolicy::Measure || (measure_missing && r.source == TileSource::Default)) {
            continue;
        }
        let cands: Vec<GemmTile> =
            GEMM_CANDIDATES.into_iter().filter(|&t| gemm_fits(&ctx.limits, t)).collect();
        let times = match measure_gemm(ctx, c, &cands, real) {
            Ok(t) => t,
            Err(e) => {
                warnings.push(format!("warning: measuring {} failed ({e}); it keeps its tile", r.class));
                continue;
            }
        };
        let (best, ms) = best_of(&times);
        tuned.tiles.gemm[c] = cands[best];
        let t = cands[best];
        (r.tile, r.source, r.ms) = (vec![t.0, t.1, t.2], TileSource::Measured, Some(ms));
        r.candidates = cands.iter().zip(&times).map(|(t, &ms)| (vec![t.0, t.1, t.2], ms)).collect();
        measured = true;
    }
    for (i, &dhs) in HEAD_CLASSES.iter().enumerate() {
        let r = &mut tuned.reports[GEMM_CLASSES + i];
        if !(policy == TunePolicy::Measure || (measure_missing && r.source == TileSource::Default)) {
            continue;
        }
        let cands = attention_candidates(dhs);
        let times = match measure_attention(ctx, dhs, &cands, real) {
            Ok(t) => t,
            Err(e) => {
                warnings.push(format!("warning: measuring {} failed ({e}); it keeps its tile", r.class));
                continue;
            }
        };
        let (best, ms) = best_of(&times);
        tuned.tiles.attention_qb[i] = cands[best];
        let kt = attention_kt(dhs);
        (r.tile, r.source, r.ms) = (vec![cands[best], kt, dhs], TileSource::Measured, Some(ms));
        r.candidates = cands.iter().zip(&times).map(|(&q, &ms)| (vec![q, kt, dhs], ms)).collect();
        measured = true;
    }
    if measured {
        if let Some(p) = &path {
            cache.entries.retain(|e| e.adapter != key);
            for r in &tuned.reports {
                if let (TileSource::Measured | TileSource::Cached, Some(ms)) = (r.source, r.ms) {
                    cache.entries.push(CacheEntry {
                        adapter: key.clone(),
                        class: r.class.clone(),
                        tile: r.tile.clone(),
                        ms,
                    });
                }
            }
            cache.format = CACHE_FORMAT;
            if let Err(e) = save_cache(p, &cache) {
                warnings.push(format!("warning: cannot write the GPU tile cache {}: {e}", p.display()));
            }
        }
    }
    tuned.warnings = warnings;
    Ok(tuned)
}

fn best_of(times: &[f64]) -> (usize, f64) {
    let mut best = 0;
    for (i, &t) in times.iter().enumerate() {
        if t < times[best] {
            best = i;
        }
    }
    (best, times[best])
}

/// Milliseconds per call of `record` (the best of a few timed submissions after one untimed one,
/// which also compiles the pipeline).
fn time_ms(
    ctx: &GpuContext,
    cache: &mut BindCache,
    reps: usize,
    record: &dyn Fn(&mut Recorder),
) -> Result<f64> {
    let mut once = |n: usize| -> Result<f64> {
        let mut rec = Recorder::new();
        for _ in 0..n {
            record(&mut rec);
        }
        let t = Instant::now();
        let idx = rec.submit(ctx, cache, None)?;
        ctx.wait(idx)?;
        Ok(t.elapsed().as_secs_f64() * 1e3 / n as f64)
    };
    once(1)?;
    let mut best = f64::INFINITY;
    for _ in 0..2 {
        best = best.min(once(reps)?);
    }
    Ok(best)
}

/// The test shape of a GEMM class: (m, n, k). Software adapters measure a smaller one.
fn gemm_shape(class: usize, real: bool) -> (usize, usize, usize) {
    let rep = |i: usize| if real { [64, 256, 1024][i] } else { [32, 64, 128][i] };
    (if real { 16384 } else { 32 }, rep(class / 3), rep(class % 3))
}

fn measure_gemm(ctx: &Arc<GpuContext>, class: usize, cands: &[GemmTile], real: bool) -> Result<Vec<f64>> {
    let (m, n, k) = gemm_shape(class, real);
    let a = filled(ctx, m * k)?;
    let w = filled(ctx, n * k + n)?;
    let out = ctx.buffer(m * n)?;
    let mut cache = BindCache::default();
    let p = GemmParams::linear(m, n, k, 0, (n * k) as u32);
    cands
        .iter()
        .map(|&t| {
            time_ms(ctx, &mut cache, if real { 8 } else { 1 }, &|rec: &mut Recorder| {
                rec.gemm_tiled(&a, &w, &w, &w, &out, p, t)
            })
        })
        .collect()
}

fn measure_attention(ctx: &Arc<GpuContext>, dhs: u32, cands: &[u32], real: bool) -> Result<Vec<f64>> {
    // self-attention of the drive transformer's shape: 21 tokens, 4 heads of the class's width
    let (seqs, l, heads, dh) = (if real { 4096 } else { 1 }, 21, if real { 4 } else { 1 }, dhs as usize);
    let w = heads * dh;
    let qkv = filled(ctx, seqs * l * 3 * w)?;
    let mask = ctx.upload_u32(&[1])?;
    let out = ctx.buffer(seqs * l * w)?;
    let mut cache = BindCache::default();
    let p: AttentionParams = super::ops::attention::self_attention(seqs, l, w, heads, false);
    let kt = attention_kt(dhs);
    cands
        .iter()
        .map(|&qb| {
            time_ms(ctx, &mut cache, if real { 8 } else { 1 }, &|rec: &mut Recorder| {
                rec.attention_tiled(&qkv, &qkv, &mask, &out, p, (qb, kt, dhs))
            })
        })
        .collect()
}

/// A buffer of `len` small, varied numbers (so the measured kernels do real arithmetic).
fn filled(ctx: &GpuContext, len: usize) -> Result<GBuf> {
    let data: Vec<f32> = (0..len).map(|i| ((i % 17) as f32 - 8.0) * 0.01).collect();
    ctx.upload_f32(&data)
}

/// `dmc devices` lines for one adapter's tiles.
pub fn describe(reports: &[TileReport]) -> Vec<String> {
    let mut lines = Vec::new();
    for r in reports {
        let src = match r.source {
            TileSource::Default => "default",
            TileSource::Cached => "cached",
            TileSource::Measured => "measured",
        };
        let tile = r.tile.iter().map(|v| v.to_string()).collect::<Vec<_>>().join("x");
        let ms = r.ms.map(|m| format!(", {m:.3} ms")).unwrap_or_default();
        lines.push(format!("{}: {tile} ({src}{ms})", r.class));
    }
    lines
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
