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

use crate::error::Result;

use self::cache::{from_cache, load_cache, save_cache, CacheEntry, CacheFile, CACHE_FORMAT};
use super::buffer::GBuf;
use super::context::GpuContext;
use super::ops::{AttentionParams, GemmParams};
use super::recorder::{BindCache, Recorder};
use super::tiles::{
    attention_candidates, attention_kt, gemm_fits, GemmTile, Tiles, GEMM_CANDIDATES, GEMM_CLASSES,
    HEAD_CLASSES,
};

pub use self::cache::{adapter_key, cache_path, cached};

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
