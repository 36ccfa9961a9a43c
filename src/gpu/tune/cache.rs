//! The tile cache of [`super`]: one JSON file per user ([`cache_path`]) holding every tuned
//! adapter's choice per class, keyed by [`adapter_key`]; an unreadable file is a warning and
//! reads as empty.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::super::context::AdapterSummary;
use super::super::shaders::Kernel;
use super::super::tiles::{
    attention_candidates, attention_kt, gemm_class_name, head_class_name, Tiles, GEMM_CANDIDATES,
    GEMM_CLASSES, HEAD_CLASSES,
};
use super::{TileReport, TileSource, Tuned};

/// The cache file: `$XDG_CACHE_HOME/dmc/gpu-tiles.json`, else `~/.cache/dmc/gpu-tiles.json`
/// (`None` when neither variable is set).
pub fn cache_path() -> Option<PathBuf> {
    let dir =
        std::env::var_os("XDG_CACHE_HOME").map(PathBuf::from).filter(|p| p.is_absolute()).or_else(|| {
            std::env::var_os("HOME").filter(|h| !h.is_empty()).map(|h| PathBuf::from(h).join(".cache"))
        })?;
    Some(dir.join("dmc").join("gpu-tiles.json"))
}

/// The cache file's contents.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub(super) struct CacheFile {
    pub(super) format: u32,
    pub(super) entries: Vec<CacheEntry>,
}

pub(super) const CACHE_FORMAT: u32 = 1;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub(super) struct CacheEntry {
    /// [`adapter_key`]: adapter, backend, driver and the kernels' hash.
    pub(super) adapter: String,
    pub(super) class: String,
    pub(super) tile: Vec<u32>,
    pub(super) ms: f64,
}

/// The cache key of an adapter: its name, backend, driver and driver version, and a hash of the
/// tuned kernels' sources (a changed kernel is measured again).
pub fn adapter_key(a: &AdapterSummary) -> String {
    let mut h = Sha256::new();
    for k in [Kernel::Gemm { vec4: true, f16: false }, Kernel::Attention] {
        h.update(k.source().as_bytes());
    }
    let hash = format!("{:x}", h.finalize());
    format!("{} | {} | {} {} | kernels {}", a.name, a.backend, a.driver, a.driver_info, &hash[..12])
}

/// Read the cache; a missing file is empty, an unreadable one is empty with a warning.
pub(super) fn load_cache(path: &std::path::Path, warnings: &mut Vec<String>) -> CacheFile {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return CacheFile::default(),
        Err(e) => {
            warnings.push(format!(
                "warning: cannot read the GPU tile cache {}: {e}; tuning again",
                path.display()
            ));
            return CacheFile::default();
        }
    };
    match serde_json::from_slice::<CacheFile>(&bytes) {
        Ok(c) if c.format == CACHE_FORMAT => c,
        Ok(c) => {
            warnings.push(format!(
                "warning: the GPU tile cache {} has format {} (expected {CACHE_FORMAT}); tuning again",
                path.display(),
                c.format
            ));
            CacheFile::default()
        }
        Err(e) => {
            warnings.push(format!(
                "warning: the GPU tile cache {} is not valid ({e}); tuning again and rewriting it",
                path.display()
            ));
            CacheFile::default()
        }
    }
}

pub(super) fn save_cache(path: &std::path::Path, c: &CacheFile) -> std::result::Result<(), String> {
    let dir = path.parent().ok_or("no directory")?;
    std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
    let body = serde_json::to_vec_pretty(c).map_err(|e| e.to_string())?;
    crate::output::write_file_atomic(path, &body).map_err(|e| e.to_string())
}

/// The cached tiles of an adapter without opening it (`dmc devices`): classes the cache lacks
/// show the default.
pub fn cached(a: &AdapterSummary) -> Tuned {
    let mut warnings = Vec::new();
    let cache = cache_path().map(|p| load_cache(&p, &mut warnings)).unwrap_or_default();
    let key = adapter_key(a);
    let mut t = from_cache(&cache, &key, &mut warnings);
    t.warnings = warnings;
    t
}

/// Default tiles overridden by the cache's valid entries for `key`; every class reported.
pub(super) fn from_cache(cache: &CacheFile, key: &str, warnings: &mut Vec<String>) -> Tuned {
    let mut tiles = Tiles::default();
    let mut reports = Vec::new();
    let find = |class: &str| cache.entries.iter().find(|e| e.adapter == key && e.class == class);
    for c in 0..GEMM_CLASSES {
        let name = gemm_class_name(c);
        let mut r = TileReport {
            class: name.clone(),
            tile: vec![tiles.gemm[c].0, tiles.gemm[c].1, tiles.gemm[c].2],
            source: TileSource::Default,
            ms: None,
            candidates: Vec::new(),
        };
        if let Some(e) = find(&name) {
            match e.tile[..] {
                [tm, tn, bk] if GEMM_CANDIDATES.contains(&(tm, tn, bk)) => {
                    tiles.gemm[c] = (tm, tn, bk);
                    (r.tile, r.source, r.ms) = (e.tile.clone(), TileSource::Cached, Some(e.ms));
                }
                _ => warnings.push(format!(
                    "warning: the GPU tile cache holds an unknown tile {:?} for {name}; ignored",
                    e.tile
                )),
            }
        }
        reports.push(r);
    }
    for (i, &dhs) in HEAD_CLASSES.iter().enumerate() {
        let name = head_class_name(i);
        let kt = attention_kt(dhs);
        let mut r = TileReport {
            class: name.clone(),
            tile: vec![tiles.attention_qb[i], kt, dhs],
            source: TileSource::Default,
            ms: None,
            candidates: Vec::new(),
        };
        if let Some(e) = find(&name) {
            match e.tile[..] {
                [qb, k, d] if k == kt && d == dhs && attention_candidates(dhs).contains(&qb) => {
                    tiles.attention_qb[i] = qb;
                    (r.tile, r.source, r.ms) = (e.tile.clone(), TileSource::Cached, Some(e.ms));
                }
                _ => warnings.push(format!(
                    "warning: the GPU tile cache holds an unknown tile {:?} for {name}; ignored",
                    e.tile
                )),
            }
        }
        reports.push(r);
    }
    Tuned { tiles, reports, warnings: Vec::new() }
}

#[cfg(test)]
mod tests {
    use super::super::super::tiles::DEFAULT_GEMM;
    use super::*;

    #[test]
    fn a_corrupt_or_foreign_cache_is_a_warning_and_reads_as_empty() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("gpu-tiles.json");
        let mut w = Vec::new();
        assert!(load_cache(&p, &mut w).entries.is_empty() && w.is_empty(), "a missing file is no warning");
        for body in [&b"{ not json"[..], b"\xff\xfe", br#"{"format": 99, "entries": []}"#, br#"[1, 2]"#] {
            std::fs::write(&p, body).unwrap();
            let mut w = Vec::new();
            assert!(load_cache(&p, &mut w).entries.is_empty());
            assert_eq!(w.len(), 1, "{w:?}");
            assert!(w[0].starts_with("warning: ") && w[0].contains("tuning again"), "{}", w[0]);
        }
        // a valid file with an entry the candidate set lacks: the default, with a warning
        let cache = CacheFile {
            format: CACHE_FORMAT,
            entries: vec![
                CacheEntry { adapter: "a".into(), class: gemm_class_name(0), tile: vec![3, 3, 3], ms: 1.0 },
                CacheEntry { adapter: "a".into(), class: gemm_class_name(1), tile: vec![16, 16, 8], ms: 1.0 },
                CacheEntry { adapter: "b".into(), class: gemm_class_name(2), tile: vec![16, 16, 8], ms: 1.0 },
            ],
        };
        save_cache(&p, &cache).unwrap();
        let mut w = Vec::new();
        let t = from_cache(&load_cache(&p, &mut w), "a", &mut w);
        assert_eq!(w.len(), 1, "{w:?}");
        assert_eq!(t.tiles.gemm[0], DEFAULT_GEMM);
        assert_eq!(t.tiles.gemm[1], (16, 16, 8));
        assert_eq!(t.tiles.gemm[2], DEFAULT_GEMM, "another adapter's entry");
        assert_eq!(t.reports[1].source, TileSource::Cached);
        assert_eq!(t.reports.len(), GEMM_CLASSES + HEAD_CLASSES.len());
    }
}
