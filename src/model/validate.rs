//! Consistency checks of a model (docs/formats.md, "Model files"): each failure is its
//! own message naming the tensor or field at fault.

use std::collections::BTreeSet;

use super::{
    ModelFile, ModelMeta, FORMAT_VERSION, NORMALIZER_KINDS, NORMALIZER_SCALE, NORMALIZER_SHIFT, PRIOR_MEANS,
    PRIOR_SIGMAS, PRIOR_WEIGHTS, WEIGHT_SUM_TOL,
};
use crate::error::{Error, Result};

impl ModelMeta {
    /// Check the metadata on its own: format version, architecture sizes, schedule,
    /// normaliser kind, prior object.
    pub fn validate(&self) -> Result<()> {
        if self.format_version != FORMAT_VERSION {
            return Err(Error::model(format!(
                "metadata format_version {} is not supported (this dmc reads {FORMAT_VERSION})",
                self.format_version
            )));
        }
        self.arch.validate().map_err(|e| Error::model(format!("metadata {}", plain(e))))?;
        if self.schedule.train_steps == 0 {
            return Err(Error::model("metadata schedule.train_steps must be at least 1"));
        }
        if self.schedule.train_steps > crate::limits::MAX_TRAIN_STEPS {
            return Err(Error::model(format!(
                "metadata schedule.train_steps = {} is more than {}",
                self.schedule.train_steps,
                crate::limits::MAX_TRAIN_STEPS
            )));
        }
        if !NORMALIZER_KINDS.contains(&self.normalizer.as_str()) {
            return Err(Error::model(format!(
                "metadata normalizer = {:?} is not one of identity, standard, minmax",
                self.normalizer
            )));
        }
        if let Some(msg) = self.prediction.sigma_data_problem(self.sigma_data, "metadata sigma_data") {
            return Err(Error::model(msg));
        }
        if let Some(s) = &self.sampling {
            s.validate(self.schedule.train_steps)?;
        }
        if let Some(n) = self.distilled_steps {
            if n == 0 || n > self.schedule.train_steps {
                return Err(Error::model(format!(
                    "metadata distilled_steps = {n} is outside 1..={} (schedule.train_steps)",
                    self.schedule.train_steps
                )));
            }
        }
        if !self.prior.is_object() {
            return Err(Error::model("metadata prior must be a JSON object (prior kind and parameters)"));
        }
        Ok(())
    }
}

impl ModelFile {
    /// Check everything a sampler relies on: metadata, every weight present with its shape and
    /// finite, no unexpected tensor, and prior / normaliser consistent with the architecture.
    pub fn validate(&self) -> Result<()> {
        let meta = &self.meta;
        meta.validate()?;
        self.validate_weights()?;
        self.validate_prior()?;
        self.validate_normalizer()
    }

    fn validate_weights(&self) -> Result<()> {
        let expected = self.meta.arch.expected_tensors();
        for (name, shape) in &expected {
            let Some(t) = self.weights.get(name) else {
                return Err(Error::model(format!("tensor `{name}` is missing (expected shape {shape:?})")));
            };
            if &t.shape != shape {
                return Err(Error::model(format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?}",
                    t.shape
                )));
            }
            check_len(name, t.shape.iter().product(), t.data.len())?;
            check_finite(name, &t.data)?;
        }
        let names: BTreeSet<&str> = expected.iter().map(|(n, _)| n.as_str()).collect();
        if let Some(extra) = self.weights.keys().find(|n| !names.contains(n.as_str())) {
            return Err(Error::model(format!(
                "tensor `{extra}` is unexpected: the {} architecture has no such weight",
                arch_kind(&self.meta)
            )));
        }
        Ok(())
    }

    fn validate_prior(&self) -> Result<()> {
        let p = &self.prior;
        let d = self.meta.arch.dim();
        let k = p.k;
        if k < 2 {
            return Err(Error::model(format!("prior has k = {k} modes, at least 2 are needed")));
        }
        check_len(PRIOR_MEANS, k * d, p.means.len()).map_err(|_| {
            Error::model(format!(
                "tensor `{PRIOR_MEANS}` has {} values, expected k x D = {k} x {d} (D = arch.dim)",
                p.means.len()
            ))
        })?;
        check_len(PRIOR_SIGMAS, k, p.sigmas.len())?;
        check_len(PRIOR_WEIGHTS, k, p.weights.len())?;
        check_finite(PRIOR_MEANS, &p.means)?;
        check_finite(PRIOR_SIGMAS, &p.sigmas)?;
        check_finite(PRIOR_WEIGHTS, &p.weights)?;
        if let Some(i) = p.sigmas.iter().position(|&s| s <= 0.0) {
            return Err(Error::model(format!(
                "tensor `{PRIOR_SIGMAS}` has {} at index {i}; sigmas must be positive",
                p.sigmas[i]
            )));
        }
        if let Some(i) = p.weights.iter().position(|&w| w < 0.0) {
            return Err(Error::model(format!(
                "tensor `{PRIOR_WEIGHTS}` has {} at index {i}; weights must be >= 0",
                p.weights[i]
            )));
        }
        let sum: f64 = p.weights.iter().map(|&w| w as f64).sum();
        if (sum - 1.0).abs() > WEIGHT_SUM_TOL {
            return Err(Error::model(format!(
                "tensor `{PRIOR_WEIGHTS}` sums to {sum:.6}, expected 1 (within {WEIGHT_SUM_TOL})"
            )));
        }
        let names = &self.meta.label_names;
        if !names.is_empty() && names.len() != k {
            return Err(Error::model(format!(
                "metadata label_names has {} names but the prior has k = {k} modes",
                names.len()
            )));
        }
        if let Some(labels) = self.meta.arch.labels() {
            if labels != k {
                return Err(Error::model(format!(
                    "metadata arch.labels = {labels} but the prior has k = {k} modes"
                )));
            }
        }
        Ok(())
    }

    fn validate_normalizer(&self) -> Result<()> {
        let n = &self.normalizer;
        let d = self.meta.arch.dim();
        check_len(NORMALIZER_SHIFT, d, n.shift.len())?;
        check_len(NORMALIZER_SCALE, d, n.scale.len())?;
        check_finite(NORMALIZER_SHIFT, &n.shift)?;
        check_finite(NORMALIZER_SCALE, &n.scale)?;
        if let Some(i) = n.scale.iter().position(|&s| s <= 0.0) {
            return Err(Error::model(format!(
                "tensor `{NORMALIZER_SCALE}` has {} at index {i}; scales must be positive",
                n.scale[i]
            )));
        }
        if self.meta.normalizer == "identity" && !n.is_identity() {
            return Err(Error::model(
                "metadata normalizer = \"identity\" but the normalizer tensors are not shift 0, scale 1",
            ));
        }
        Ok(())
    }
}

/// The value count of a tensor must match its shape (or the count the model implies).
pub(super) fn check_len(name: &str, expected: usize, found: usize) -> Result<()> {
    if expected != found {
        return Err(Error::model(format!("tensor `{name}` has {found} values, expected {expected}")));
    }
    Ok(())
}

/// Every value finite; the first offender is named with its flat index.
pub(super) fn check_finite(name: &str, data: &[f32]) -> Result<()> {
    match data.iter().position(|x| !x.is_finite()) {
        Some(i) => {
            Err(Error::model(format!("tensor `{name}` has a non-finite value ({}) at index {i}", data[i])))
        }
        None => Ok(()),
    }
}

fn arch_kind(meta: &ModelMeta) -> &'static str {
    match meta.arch {
        crate::nn::ArchConfig::Mlp(_) => "mlp",
        crate::nn::ArchConfig::Transformer(_) => "transformer",
        crate::nn::ArchConfig::Unet1d(_) => "unet1d",
    }
}

/// The message of an error without its variant's prefix.
fn plain(e: Error) -> String {
    match e {
        Error::Invalid(m) | Error::Model(m) | Error::Data(m) | Error::Gpu(m) => m,
        other => other.to_string(),
    }
}
