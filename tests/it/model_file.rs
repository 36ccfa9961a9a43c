//! Model file (docs/formats.md, "Model files"): round trips in every dtype, and one test per validation
//! failure, each checking that the message names what is wrong.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};

use dmc::model::{file_hash, random_model, ModelFile, WeightDtype, META_KEY};
use dmc::nn::{ArchConfig, MlpConfig, TransformerConfig};
use dmc::tensor::Tensor;
use dmc::Error;
use safetensors::tensor::{Dtype, View};
use safetensors::SafeTensors;

// ---------- helpers ----------

fn mlp(labels: Option<usize>) -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 3,
        hidden: 8,
        blocks: 2,
        ratio: 2,
        time_dim: 8,
        cond_dim: Some(2),
        labels,
    })
}

fn transformer() -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: 8,
        tokens: 4,
        width: 8,
        heads: 2,
        layers: 1,
        ratio: 2,
        time_dim: 8,
        ctx_dim: Some(5),
        ctx_layers: 1,
        cond_dim: None,
        labels: None,
    })
}

/// A valid 3-mode mlp model.
fn valid() -> ModelFile {
    random_model(mlp(None), 3, 7)
}

struct Raw {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl View for Raw {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn f32_raw(shape: Vec<usize>, v: &[f32]) -> Raw {
    Raw { dtype: Dtype::F32, shape, data: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
}

type Parts = (BTreeMap<String, Raw>, HashMap<String, String>);

/// Split a file into its tensors and metadata with the safetensors crate.
fn explode(bytes: &[u8]) -> Parts {
    let st = SafeTensors::deserialize(bytes).unwrap();
    let tensors = st
        .iter()
        .map(|(n, v)| {
            (n.to_string(), Raw { dtype: v.dtype(), shape: v.shape().to_vec(), data: v.data().to_vec() })
        })
        .collect();
    let (_, meta) = SafeTensors::read_metadata(bytes).unwrap();
    (tensors, meta.metadata().clone().unwrap_or_default())
}

fn assemble((tensors, meta): Parts) -> Vec<u8> {
    safetensors::serialize(tensors, Some(meta)).unwrap()
}

/// The file a model would be, written without validation (to build invalid files).
fn unchecked_bytes(m: &ModelFile) -> Vec<u8> {
    let mut t: BTreeMap<String, Raw> =
        m.weights.iter().map(|(n, w)| (n.clone(), f32_raw(w.shape.clone(), &w.data))).collect();
    let (k, d) = (m.prior.k, m.prior.means.len() / m.prior.k.max(1));
    t.insert("prior.means".into(), f32_raw(vec![k, d], &m.prior.means));
    t.insert("prior.sigmas".into(), f32_raw(vec![m.prior.sigmas.len()], &m.prior.sigmas));
    t.insert("prior.weights".into(), f32_raw(vec![m.prior.weights.len()], &m.prior.weights));
    t.insert("normalizer.shift".into(), f32_raw(vec![m.normalizer.shift.len()], &m.normalizer.shift));
    t.insert("normalizer.scale".into(), f32_raw(vec![m.normalizer.scale.len()], &m.normalizer.scale));
    let meta = HashMap::from([(META_KEY.to_string(), serde_json::to_string(&m.meta).unwrap())]);
    assemble((t, meta))
}

/// Load `bytes`, expecting a model error; returns its message.
fn load_err(bytes: &[u8]) -> String {
    match ModelFile::from_bytes(bytes) {
        Ok(_) => panic!("invalid file was accepted"),
        Err(e @ Error::Model(_)) => e.to_string(),
        Err(e) => panic!("expected a model error, got {e}"),
    }
}

fn assert_mentions(msg: &str, words: &[&str]) {
    for w in words {
        assert!(msg.contains(w), "message {msg:?} should mention {w:?}");
    }
}

fn valid_bytes() -> Vec<u8> {
    valid().to_bytes(WeightDtype::F32).unwrap()
}

fn edit_meta(f: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let (t, mut meta) = explode(&valid_bytes());
    let mut v: serde_json::Value = serde_json::from_str(&meta[META_KEY]).unwrap();
    f(&mut v);
    meta.insert(META_KEY.into(), v.to_string());
    assemble((t, meta))
}

fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let den: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum();
    (num / den).sqrt()
}

// ---------- round trips ----------

#[test]
fn f32_round_trip_is_bit_identical() {
    for m in [valid(), random_model(transformer(), 4, 11), random_model(mlp(Some(3)), 3, 5)] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        m.save(&path, WeightDtype::F32).unwrap();
        let back = ModelFile::load(&path).unwrap().model;
        assert_eq!(back.meta, m.meta);
        assert_eq!(back.weights.keys().collect::<Vec<_>>(), m.weights.keys().collect::<Vec<_>>());
        for (name, t) in &m.weights {
            let b = &back.weights[name];
            assert_eq!(b.shape, t.shape, "{name}");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&b.data), bits(&t.data), "{name}");
        }
        assert_eq!(back.prior, m.prior);
        assert_eq!(back.normalizer, m.normalizer);
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["m.safetensors"], "no temporary file left beside the model");
    }
}

#[test]
fn f16_round_trip_within_tolerance() {
    let m = valid();
    let bytes = m.to_bytes(WeightDtype::F16).unwrap();
    let (t, _) = explode(&bytes);
    assert_eq!(t["in_proj.weight"].dtype, Dtype::F16);
    assert_eq!(t["prior.means"].dtype, Dtype::F32, "prior tensors stay f32");
    assert_eq!(t["normalizer.scale"].dtype, Dtype::F32, "normalizer tensors stay f32");
    let back = ModelFile::from_bytes(&bytes).unwrap().model;
    for (name, w) in &m.weights {
        let b = &back.weights[name].data;
        assert!(rel_err(&w.data, b) < 1e-3, "{name}: relative error {}", rel_err(&w.data, b));
        for (x, y) in w.data.iter().zip(b) {
            assert!((x - y).abs() <= 1e-3 * x.abs() + 1e-7, "{name}: {x} vs {y}");
        }
    }
    assert_eq!(back.prior, m.prior);
    assert_eq!(back.normalizer, m.normalizer);
}

#[test]
fn bf16_file_is_readable() {
    let m = valid();
    let (mut t, meta) = explode(&valid_bytes());
    for (name, raw) in t.iter_mut() {
        if !name.starts_with("prior.") && !name.starts_with("normalizer.") {
            let vals = &m.weights[name].data;
            raw.dtype = Dtype::BF16;
            raw.data = vals.iter().flat_map(|&v| half::bf16::from_f32(v).to_le_bytes()).collect();
        }
    }
    let back = ModelFile::from_bytes(&assemble((t, meta))).unwrap().model;
    for (name, w) in &m.weights {
        let b = &back.weights[name].data;
        assert!(rel_err(&w.data, b) < 1e-2, "{name}: relative error {}", rel_err(&w.data, b));
        for (x, y) in w.data.iter().zip(b) {
            assert!((x - y).abs() <= 8e-3 * x.abs(), "{name}: {x} vs {y}");
        }
    }
}

#[test]
fn hash_is_stable_and_changes_with_one_byte() {
    let m = valid();
    let a = m.to_bytes(WeightDtype::F32).unwrap();
    assert_eq!(a, m.to_bytes(WeightDtype::F32).unwrap(), "serialisation is deterministic");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    m.save(&path, WeightDtype::F32).unwrap();
    let loaded = ModelFile::load(&path).unwrap();
    assert_eq!(loaded.hash, file_hash(&std::fs::read(&path).unwrap()));
    assert_eq!(loaded.hash, ModelFile::from_bytes(&a).unwrap().hash);
    assert!(loaded.hash.starts_with("sha256:") && loaded.hash.len() == 7 + 64);
    // Flip the lowest mantissa bit of the last value: still a valid file, another hash.
    let mut b = a.clone();
    *b.last_mut().unwrap() ^= 1;
    let other = ModelFile::from_bytes(&b).unwrap();
    assert_ne!(other.hash, loaded.hash);
    assert_eq!(file_hash(b"abc"), "sha256:ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
}

#[test]
fn load_error_names_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");
    std::fs::write(&path, b"abc").unwrap();
    let msg = ModelFile::load(&path).unwrap_err().to_string();
    assert_mentions(&msg, &["bad.safetensors", "truncated"]);
    let missing = ModelFile::load(dir.path().join("none.safetensors")).unwrap_err();
    assert!(matches!(missing, Error::Io { .. }));
}

#[test]
fn save_refuses_an_invalid_model_and_leaves_nothing() {
    let mut m = valid();
    m.prior.sigmas[0] = -1.0;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let msg = m.save(&path, WeightDtype::F32).unwrap_err().to_string();
    assert_mentions(&msg, &["prior.sigmas"]);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn f16_overflow_is_refused_on_save() {
    let mut m = valid();
    m.weights.get_mut("blocks.1.t.weight").unwrap().data[4] = 1e6;
    let msg = m.to_bytes(WeightDtype::F16).unwrap_err().to_string();
    assert_mentions(&msg, &["blocks.1.t.weight", "index 4", "f16"]);
    assert!(m.to_bytes(WeightDtype::F32).is_ok());
}

// ---------- framing ----------

#[test]
fn file_shorter_than_length_prefix() {
    assert_mentions(&load_err(&valid_bytes()[..5]), &["truncated", "5 bytes"]);
}

#[test]
fn truncated_data() {
    let b = valid_bytes();
    assert_mentions(&load_err(&b[..b.len() - 10]), &["truncated"]);
}

#[test]
fn header_longer_than_file() {
    let b = valid_bytes();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    assert_mentions(&load_err(&b[..8 + n / 2]), &["truncated", "header declares"]);
}

#[test]
fn huge_declared_header() {
    let mut b = valid_bytes();
    b[..8].copy_from_slice(&200_000_000u64.to_le_bytes());
    assert_mentions(&load_err(&b), &["200000000", "limit"]);
    b[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    assert_mentions(&load_err(&b), &["limit"]);
    // Through a path too (checked against the file size before the file is read).
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.safetensors");
    std::fs::write(&path, &b).unwrap();
    assert_mentions(&ModelFile::load(&path).unwrap_err().to_string(), &["huge.safetensors", "limit"]);
    let n = 2 * b.len() as u64;
    b[..8].copy_from_slice(&n.to_le_bytes());
    std::fs::write(&path, &b).unwrap();
    assert_mentions(&ModelFile::load(&path).unwrap_err().to_string(), &["huge.safetensors", "truncated"]);
}

#[test]
fn corrupted_header_json() {
    let mut b = valid_bytes();
    b[8] = b'[';
    b[9] = b'!';
    assert_mentions(&load_err(&b), &["header is not valid JSON"]);
}

#[test]
fn stray_bytes_after_data() {
    let mut b = valid_bytes();
    b.extend_from_slice(&[0; 4]);
    assert_mentions(&load_err(&b), &["4 stray bytes"]);
}

#[test]
fn unsupported_dtype() {
    let (mut t, meta) = explode(&valid_bytes());
    t.get_mut("out_ln.bias").unwrap().dtype = Dtype::I32;
    assert_mentions(&load_err(&assemble((t, meta))), &["out_ln.bias", "I32", "F32, F16 or BF16"]);
}

// ---------- metadata ----------

#[test]
fn missing_dmc_metadata() {
    let (t, _) = explode(&valid_bytes());
    assert_mentions(&load_err(&assemble((t, HashMap::new()))), &["no `dmc`"]);
}

#[test]
fn dmc_metadata_not_json() {
    let (t, mut meta) = explode(&valid_bytes());
    meta.insert(META_KEY.into(), "{\"format_version\": 1,".into());
    assert_mentions(&load_err(&assemble((t, meta))), &["`dmc` metadata is not valid JSON"]);
}

#[test]
fn dmc_metadata_missing_field() {
    let b = edit_meta(|v| {
        v.as_object_mut().unwrap().remove("schedule");
    });
    assert_mentions(&load_err(&b), &["`dmc` metadata is invalid", "schedule"]);
}

#[test]
fn wrong_format_version() {
    let b = edit_meta(|v| v["format_version"] = 2.into());
    assert_mentions(&load_err(&b), &["format_version 2", "not supported"]);
}

#[test]
fn invalid_arch() {
    let b = edit_meta(|v| v["arch"]["time_dim"] = 7.into());
    assert_mentions(&load_err(&b), &["arch.time_dim"]);
}

#[test]
fn zero_train_steps() {
    let b = edit_meta(|v| v["schedule"]["train_steps"] = 0.into());
    assert_mentions(&load_err(&b), &["schedule.train_steps"]);
}

#[test]
fn unknown_normalizer_kind() {
    let b = edit_meta(|v| v["normalizer"] = "zscore".into());
    assert_mentions(&load_err(&b), &["normalizer", "zscore"]);
}

#[test]
fn identity_normalizer_with_other_values() {
    let b = edit_meta(|v| v["normalizer"] = "identity".into());
    assert_mentions(&load_err(&b), &["identity", "normalizer"]);
}

// ---------- weights ----------

#[test]
fn wrong_shape() {
    let (mut t, meta) = explode(&valid_bytes());
    t.insert("in_proj.weight".into(), f32_raw(vec![8, 4], &[0.5; 32]));
    assert_mentions(&load_err(&assemble((t, meta))), &["in_proj.weight", "[8, 4]", "expected [8, 3]"]);
}

#[test]
fn missing_tensor() {
    let (mut t, meta) = explode(&valid_bytes());
    t.remove("blocks.1.l1.bias");
    assert_mentions(&load_err(&assemble((t, meta))), &["blocks.1.l1.bias", "missing"]);
}

#[test]
fn unexpected_tensor() {
    let (mut t, meta) = explode(&valid_bytes());
    t.insert("blocks.2.ln.weight".into(), f32_raw(vec![8], &[1.0; 8]));
    assert_mentions(&load_err(&assemble((t, meta))), &["unexpected", "blocks.2.ln.weight"]);
}

#[test]
fn nan_weight() {
    let mut m = valid();
    m.weights.get_mut("out_proj.weight").unwrap().data[5] = f32::NAN;
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["out_proj.weight", "non-finite", "index 5"]);
}

#[test]
fn infinite_f16_weight() {
    let (mut t, meta) = explode(&valid().to_bytes(WeightDtype::F16).unwrap());
    let raw = t.get_mut("time.l1.weight").unwrap();
    raw.data[6..8].copy_from_slice(&half::f16::INFINITY.to_le_bytes());
    assert_mentions(&load_err(&assemble((t, meta))), &["time.l1.weight", "non-finite", "index 3"]);
}

// ---------- prior and normaliser consistency ----------

#[test]
fn missing_prior_tensor() {
    let (mut t, meta) = explode(&valid_bytes());
    t.remove("prior.sigmas");
    assert_mentions(&load_err(&assemble((t, meta))), &["prior.sigmas", "missing"]);
}

#[test]
fn prior_means_dim_differs_from_arch() {
    let (mut t, meta) = explode(&valid_bytes());
    t.insert("prior.means".into(), f32_raw(vec![3, 4], &[0.1; 12]));
    assert_mentions(&load_err(&assemble((t, meta))), &["prior.means", "[3, 4]", "expected [3, 3]"]);
}

#[test]
fn prior_sigmas_length_differs_from_k() {
    let (mut t, meta) = explode(&valid_bytes());
    t.insert("prior.sigmas".into(), f32_raw(vec![2], &[1.0; 2]));
    assert_mentions(&load_err(&assemble((t, meta))), &["prior.sigmas", "[2]", "expected [3]"]);
}

#[test]
fn prior_needs_two_modes() {
    let mut m = valid();
    m.prior = dmc::model::PriorTensors { means: vec![0.0; 3], k: 1, sigmas: vec![1.0], weights: vec![1.0] };
    m.meta.label_names.clear();
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["k = 1", "at least 2"]);
}

#[test]
fn non_positive_sigma() {
    let mut m = valid();
    m.prior.sigmas[2] = 0.0;
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["prior.sigmas", "index 2", "positive"]);
}

#[test]
fn negative_prior_weight() {
    let mut m = valid();
    m.prior.weights = vec![1.2, -0.2, 0.0];
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["prior.weights", "index 1", ">= 0"]);
}

#[test]
fn prior_weights_do_not_sum_to_one() {
    let mut m = valid();
    m.prior.weights = vec![0.5, 0.3, 0.1];
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["prior.weights", "sums to 0.9"]);
    m.prior.weights = vec![0.5, 0.3, 0.20005];
    assert!(ModelFile::from_bytes(&unchecked_bytes(&m)).is_ok(), "within 1e-4 is accepted");
}

#[test]
fn label_names_length_differs_from_k() {
    let mut m = valid();
    m.meta.label_names.pop();
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["label_names", "2 names", "k = 3"]);
    m.meta.label_names.clear();
    assert!(ModelFile::from_bytes(&unchecked_bytes(&m)).is_ok(), "empty label_names is fine");
}

#[test]
fn conditional_labels_differ_from_k() {
    let mut m = random_model(mlp(Some(4)), 4, 3);
    m.meta.label_names.clear();
    m.prior.k = 3;
    m.prior.means.truncate(9);
    m.prior.sigmas.truncate(3);
    m.prior.weights = vec![0.25, 0.25, 0.5];
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["arch.labels = 4", "k = 3"]);
}

#[test]
fn normalizer_scale_not_positive() {
    let mut m = valid();
    m.normalizer.scale[1] = -0.5;
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["normalizer.scale", "index 1", "positive"]);
}

#[test]
fn normalizer_shift_wrong_length() {
    let mut m = valid();
    m.normalizer.shift.push(0.0);
    assert_mentions(&load_err(&unchecked_bytes(&m)), &["normalizer.shift", "[4]", "expected [3]"]);
}

#[test]
fn in_memory_validation_checks_tensor_data_length() {
    let mut m = valid();
    m.weights.insert("out_ln.bias".into(), Tensor { shape: vec![8], data: vec![0.0; 7] });
    assert_mentions(&m.validate().unwrap_err().to_string(), &["out_ln.bias", "7 values"]);
}

/// Interop: a model file written by Python's safetensors from docs/formats.md, "Model files" names loads in
/// dmc, and a dmc file loads in Python with the `dmc` metadata intact (skipped without numpy/safetensors).
#[test]
fn python_written_model_loads() {
    let probe =
        std::process::Command::new("python3").args(["-c", "import numpy, safetensors.numpy"]).output();
    if !probe.map(|o| o.status.success()).unwrap_or(false) {
        // under CI (CI=true) this is a failure: .ci/run installs both
        dmc::testing::skip("python3 with numpy and safetensors not available");
        return;
    }
    let m = random_model(transformer(), 3, 9);
    let dir = tempfile::tempdir().unwrap();
    let spec: Vec<(String, Vec<usize>)> = m.meta.arch.expected_tensors();
    let job = serde_json::json!({ "tensors": spec, "dmc": serde_json::to_string(&m.meta).unwrap(), "k": 3, "d": 8 });
    std::fs::write(dir.path().join("job.json"), job.to_string()).unwrap();
    m.save(dir.path().join("ours.safetensors"), WeightDtype::F16).unwrap();
    let script = r#"
import json, sys, numpy as np
from safetensors.numpy import save_file
from safetensors import safe_open
d = sys.argv[1]
job = json.load(open(d + "/job.json"))
rng = np.random.default_rng(0)
t = {name: rng.standard_normal(shape).astype(np.float16) for name, shape in job["tensors"]}
k, D = job["k"], job["d"]
t["prior.means"] = rng.standard_normal((k, D)).astype(np.float32)
t["prior.sigmas"] = np.ones(k, np.float32)
t["prior.weights"] = np.full(k, 1.0 / k, np.float32)
t["normalizer.shift"] = np.zeros(D, np.float32)
t["normalizer.scale"] = np.full(D, 2.0, np.float32)
save_file(t, d + "/py.safetensors", metadata={"dmc": job["dmc"]})
np.save(d + "/probe.npy", t["tok_in.weight"].astype(np.float32))
with safe_open(d + "/ours.safetensors", "np") as f:
    meta = json.loads(f.metadata()["dmc"])
    assert meta["arch"]["kind"] == "transformer" and meta["arch"]["heads"] == 2, meta
    assert f.get_tensor("tok_in.weight").dtype == np.float16
    assert f.get_tensor("prior.means").dtype == np.float32
"#;
    let out = std::process::Command::new("python3").args(["-c", script]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let back = ModelFile::load(dir.path().join("py.safetensors")).unwrap().model;
    assert_eq!(back.meta, m.meta);
    assert_eq!(back.normalizer.scale, vec![2.0; 8]);
    let probe = std::fs::read(dir.path().join("probe.npy")).unwrap();
    let data_start = 10 + u16::from_le_bytes([probe[8], probe[9]]) as usize;
    let expect: Vec<f32> =
        probe[data_start..].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    assert_eq!(back.weights["tok_in.weight"].data, expect);
}
