//! Training checkpoints (`--checkpoint-every`, `--resume`): weights, EMA weights, AdamW moments,
//! the step and the loss history, in one safetensors file. Resuming restores all of it, and the
//! batches of step s are a pure function of (seed, s), so a resumed run ends with the same bits
//! as an uninterrupted one.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::output::write_file_atomic;
use crate::tensor::{Raw, Tensor, Weights};

use super::optim::AdamW;

/// What a checkpoint records besides tensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Optimisation steps done.
    pub step: usize,
    /// The run's configuration as JSON; a resume must match it.
    pub config: serde_json::Value,
    /// Mean loss of every step done so far.
    pub losses: Vec<f64>,
    /// The learning rate of every step done so far (absent in older checkpoints).
    #[serde(default)]
    pub lrs: Vec<f64>,
}

/// Everything needed to continue a run.
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// The run it belongs to and where it stopped.
    pub meta: CheckpointMeta,
    /// The parameters.
    pub params: Weights,
    /// Their moving average.
    pub ema: Weights,
    /// The optimiser's state.
    pub adam: AdamW,
}

const KEY: &str = "dmc_checkpoint";

impl Checkpoint {
    /// Write atomically to `path`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut views: Vec<(String, Raw)> = Vec::new();
        for (name, t) in &self.params {
            views.push((format!("param/{name}"), Raw::f32(t.shape.clone(), &t.data)));
            views.push((format!("ema/{name}"), Raw::f32(t.shape.clone(), &self.ema[name].data)));
            views.push((format!("adam_m/{name}"), Raw::f32(t.shape.clone(), &self.adam.m[name])));
            views.push((format!("adam_v/{name}"), Raw::f32(t.shape.clone(), &self.adam.v[name])));
        }
        let mut meta = serde_json::to_value(&self.meta).map_err(|e| Error::invalid(e.to_string()))?;
        meta["adam_step"] = self.adam.step.into();
        meta["adam"] = serde_json::to_value(&self.adam.config).map_err(|e| Error::invalid(e.to_string()))?;
        let info = HashMap::from([(KEY.to_string(), meta.to_string())]);
        let bytes = safetensors::serialize(views, Some(info))
            .map_err(|e| Error::invalid(format!("checkpoint: {e}")))?;
        write_file_atomic(path, &bytes)
    }

    /// Read a checkpoint written by [`Checkpoint::save`].
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = crate::limits::read_safetensors(path)?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// Parse the bytes of a checkpoint file; errors name it as `name`.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        let bad = |m: String| Error::data(format!("checkpoint {name}: {m}"));
        let st = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("not a checkpoint ({e})")))?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
        let raw = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(KEY))
            .ok_or_else(|| bad("no dmc_checkpoint metadata".into()))?;
        let v: serde_json::Value = serde_json::from_str(raw).map_err(|e| bad(e.to_string()))?;
        let meta: CheckpointMeta = serde_json::from_value(v.clone()).map_err(|e| bad(e.to_string()))?;
        let adam_config = serde_json::from_value(v["adam"].clone()).map_err(|e| bad(e.to_string()))?;
        let adam_step = v["adam_step"].as_u64().ok_or_else(|| bad("no adam_step".into()))? as usize;
        let mut groups: [BTreeMap<String, Tensor>; 4] = Default::default();
        for (name, t) in st.tensors() {
            if t.dtype() != Dtype::F32 {
                return Err(bad(format!("tensor `{name}` is not f32")));
            }
            let data: Vec<f32> =
                t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            let (group, pname) =
                name.split_once('/').ok_or_else(|| bad(format!("unexpected tensor `{name}`")))?;
            let g = match group {
                "param" => 0,
                "ema" => 1,
                "adam_m" => 2,
                "adam_v" => 3,
                _ => return Err(bad(format!("unexpected tensor `{name}`"))),
            };
            groups[g].insert(pname.to_string(), Tensor::new(t.shape().to_vec(), data));
        }
        let [params, ema, m, v] = groups;
        let flat = |w: BTreeMap<String, Tensor>| w.into_iter().map(|(k, t)| (k, t.data)).collect();
        let adam = AdamW { config: adam_config, step: adam_step, m: flat(m), v: flat(v) };
        Ok(Self { meta, params, ema, adam })
    }
}
