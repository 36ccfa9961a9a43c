//! Test-only: diffusers' own `UNet1DModel` as a fixture
//! (`tests/fixtures/unet1d_reference.{json,safetensors}`, written by
//! `scripts/diffusers_unet1d_reference.py`): its config, its state dict, a batch's sample,
//! steps, time embedding, output, cotangent and the gradient of `sum(out * cotangent)` with
//! respect to the sample. The network itself is tested on it through the library
//! (`nn::unet1d`'s tests); here the time embedding kernel is checked against diffusers'.

use std::collections::HashMap;

use safetensors::SafeTensors;
use serde_json::Value;

use super::*;

fn fixture_path(ext: &str) -> String {
    format!("{}/tests/fixtures/unet1d_reference.{ext}", env!("CARGO_MANIFEST_DIR"))
}

/// Every number of a nested JSON list, in order.
fn flat(v: &Value, out: &mut Vec<f64>) {
    match v {
        Value::Array(a) => a.iter().for_each(|x| flat(x, out)),
        x => out.push(x.as_f64().expect("a number")),
    }
}

pub(crate) fn numbers(v: &Value) -> Vec<f64> {
    let mut out = Vec::new();
    flat(v, &mut out);
    out
}

/// The fixture's config and tensors.
pub(crate) struct Fixture {
    pub(crate) cfg: Value,
    pub(crate) weights: HashMap<String, (Vec<usize>, Vec<f32>)>,
    pub(crate) json: Value,
}

impl Fixture {
    pub(crate) fn load() -> Self {
        let json: Value =
            serde_json::from_str(&std::fs::read_to_string(fixture_path("json")).expect("fixture json"))
                .unwrap();
        let bytes = std::fs::read(fixture_path("safetensors")).expect("fixture weights");
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let weights = st
            .tensors()
            .into_iter()
            .map(|(name, t)| {
                assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
                let data =
                    t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                (name, (t.shape().to_vec(), data))
            })
            .collect();
        Self { cfg: json["config"].clone(), weights, json }
    }

    pub(crate) fn usize(&self, key: &str) -> usize {
        self.cfg[key].as_u64().unwrap_or_else(|| panic!("config {key}")) as usize
    }
}

#[test]
fn time_embedding_matches_diffusers() {
    let fx = Fixture::load();
    let e = fx.cfg["block_out_channels"][0].as_u64().unwrap() as usize;
    let want = numbers(&fx.json["time_proj"]);
    let mut got = Vec::new();
    for k in numbers(&fx.json["timesteps"]) {
        let mut row = vec![0.0f64; e];
        unet_time_embedding(k as usize, &mut row);
        got.extend(row);
    }
    assert_eq!(got.len(), want.len());
    // diffusers computes the embedding in f32: its argument k f_j is off by up to k ulp(f32)
    let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-5, "time embedding off by {worst}");
}
