//! The sampler a model recommends (docs/formats.md, "Recorded sampler"): the `sampling` object
//! of the `dmc` metadata, as diffusers ships a scheduler config beside its weights.
//!
//! `{"sampler": "ddim", "steps": 4, "spacing": "trailing", "eta_ddim": 0}`: every key is
//! optional, an empty object and unknown keys are refused. `dmc sample`, `dmc eval` and `dmc
//! bench` take a recorded field where its flag is not given (flag > model > built-in default,
//! per field) and say so on stderr.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::process::SamplerKind;
use crate::schedule::Spacing;

/// The `sampling` object of a model's metadata.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingMeta {
    /// The reverse update rule (`ddpm`, `ddim`, `dpm++2m`, `dpm++2m-sde`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sampler: Option<SamplerKind>,
    /// Sampling steps S, in `1..=T`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<usize>,
    /// Placement of the S steps (`trailing`, `leading`, `linspace`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spacing: Option<Spacing>,
    /// DDIM's eta in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eta_ddim: Option<f64>,
}

/// The keys a `sampling` object may hold.
pub const SAMPLING_KEYS: [&str; 4] = ["sampler", "steps", "spacing", "eta_ddim"];

fn names<T: clap::ValueEnum>() -> String {
    T::value_variants()
        .iter()
        .filter_map(|v| v.to_possible_value().map(|p| p.get_name().to_string()))
        .collect::<Vec<_>>()
        .join(", ")
}

impl SamplingMeta {
    /// Parse a `sampling` JSON value key by key, so that an error names the key at fault
    /// (`metadata sampling.sampler: unknown sampler "x" (ddpm, ...)`). Ranges that need the
    /// schedule are checked by [`SamplingMeta::validate`].
    pub fn from_json(v: &serde_json::Value) -> Result<Self> {
        let bad = |key: &str, m: String| Error::model(format!("metadata sampling.{key}: {m}"));
        let obj = v.as_object().ok_or_else(|| {
            Error::model(format!(
                "metadata sampling must be a JSON object ({}), got {v}",
                SAMPLING_KEYS.join(", ")
            ))
        })?;
        if let Some(k) = obj.keys().find(|k| !SAMPLING_KEYS.contains(&k.as_str())) {
            return Err(Error::model(format!(
                "metadata sampling.{k} is not a known key (sampling holds {})",
                SAMPLING_KEYS.join(", ")
            )));
        }
        let mut out = Self::default();
        if let Some(s) = obj.get("sampler") {
            let name = s.as_str().ok_or_else(|| bad("sampler", format!("expected a name, got {s}")))?;
            out.sampler = Some(<SamplerKind as clap::ValueEnum>::from_str(name, false).map_err(|_| {
                bad("sampler", format!("unknown sampler {name:?} ({})", names::<SamplerKind>()))
            })?);
        }
        if let Some(s) = obj.get("steps") {
            out.steps = Some(
                s.as_u64()
                    .and_then(|n| usize::try_from(n).ok())
                    .ok_or_else(|| bad("steps", format!("expected a whole number of steps, got {s}")))?,
            );
        }
        if let Some(s) = obj.get("spacing") {
            let name = s.as_str().ok_or_else(|| bad("spacing", format!("expected a name, got {s}")))?;
            out.spacing =
                Some(<Spacing as clap::ValueEnum>::from_str(name, false).map_err(|_| {
                    bad("spacing", format!("unknown spacing {name:?} ({})", names::<Spacing>()))
                })?);
        }
        if let Some(s) = obj.get("eta_ddim") {
            out.eta_ddim =
                Some(s.as_f64().ok_or_else(|| bad("eta_ddim", format!("expected a number, got {s}")))?);
        }
        Ok(out)
    }

    /// Check the fields against a schedule of `t_max` steps: a non-empty object, steps in
    /// `1..=T`, eta_ddim in [0, 1] and only with the ddim sampler.
    pub fn validate(&self, t_max: usize) -> Result<()> {
        if *self == Self::default() {
            return Err(Error::model(format!(
                "metadata sampling is empty: record at least one of {}",
                SAMPLING_KEYS.join(", ")
            )));
        }
        if let Some(s) = self.steps {
            if s == 0 || s > t_max {
                return Err(Error::model(format!(
                    "metadata sampling.steps = {s} is outside 1..={t_max} (schedule.train_steps)"
                )));
            }
        }
        if let Some(e) = self.eta_ddim {
            if !(0.0..=1.0).contains(&e) {
                return Err(Error::model(format!("metadata sampling.eta_ddim = {e} is outside [0, 1]")));
            }
            if self.sampler.is_some_and(|s| s != SamplerKind::Ddim) {
                return Err(Error::model(format!(
                    "metadata sampling.eta_ddim is read by the ddim sampler only, not by {}",
                    crate::options::eval::flag_name(&self.sampler.expect("checked"))
                )));
            }
        }
        Ok(())
    }

    /// Parse `SAMPLER:STEPS[:SPACING]` (`dmc train --record-sampler`, `dmc record-sampler`),
    /// e.g. `dpm++2m:20` or `ddim:4:trailing`; `flag` names the option in errors.
    pub fn parse_spec(flag: &str, s: &str) -> Result<Self> {
        let bad = |m: String| Error::invalid(format!("{flag} `{s}`: {m}"));
        let parts: Vec<&str> = s.split(':').map(str::trim).collect();
        if !(2..=3).contains(&parts.len()) {
            return Err(bad(
                "expected SAMPLER:STEPS or SAMPLER:STEPS:SPACING, e.g. dpm++2m:20:trailing".into()
            ));
        }
        let sampler = <SamplerKind as clap::ValueEnum>::from_str(parts[0], false)
            .map_err(|_| bad(format!("unknown sampler `{}` ({})", parts[0], names::<SamplerKind>())))?;
        let steps: usize = parts[1]
            .parse()
            .ok()
            .filter(|&n: &usize| n > 0)
            .ok_or_else(|| bad(format!("steps `{}` must be a whole number >= 1", parts[1])))?;
        let spacing = parts
            .get(2)
            .map(|p| {
                <Spacing as clap::ValueEnum>::from_str(p, false)
                    .map_err(|_| bad(format!("unknown spacing `{p}` ({})", names::<Spacing>())))
            })
            .transpose()?;
        Ok(Self { sampler: Some(sampler), steps: Some(steps), spacing, eta_ddim: None })
    }
}

/// A reverse chain's settings after the flags, the model's record and the built-in defaults
/// (flag > model > default, per field), and where each came from.
#[derive(Clone, Debug, PartialEq)]
pub struct ResolvedChain {
    /// The sampler.
    pub sampler: SamplerKind,
    /// `None`: all T steps.
    pub steps: Option<usize>,
    /// The spacing of the steps.
    pub spacing: Spacing,
    /// DDIM's eta (0: deterministic).
    pub eta_ddim: f64,
    /// The fields taken from the model's record, by flag name (`--sampler`, `--steps`, ...).
    pub from_model: Vec<&'static str>,
}

impl ResolvedChain {
    /// Resolve each field: the flag's value if given, else the model's record, else the default
    /// (ddpm, all steps, trailing, eta 0).
    pub fn resolve(
        sampler: Option<SamplerKind>,
        steps: Option<usize>,
        spacing: Option<Spacing>,
        eta_ddim: Option<f64>,
        recorded: Option<&SamplingMeta>,
    ) -> Self {
        let rec = recorded.cloned().unwrap_or_default();
        let mut from_model = Vec::new();
        let mut pick = |flag: &'static str, given: bool, has: bool| {
            if !given && has {
                from_model.push(flag);
            }
        };
        pick("--sampler", sampler.is_some(), rec.sampler.is_some());
        pick("--steps", steps.is_some(), rec.steps.is_some());
        pick("--spacing", spacing.is_some(), rec.spacing.is_some());
        // a recorded eta belongs to a recorded ddim: a flag's other sampler does not take it
        let sampler_v = sampler.or(rec.sampler).unwrap_or(SamplerKind::Ddpm);
        let rec_eta = rec.eta_ddim.filter(|_| sampler_v == SamplerKind::Ddim);
        pick("--eta-ddim", eta_ddim.is_some(), rec_eta.is_some());
        Self {
            sampler: sampler_v,
            steps: steps.or(rec.steps),
            spacing: spacing.or(rec.spacing).unwrap_or(Spacing::Trailing),
            eta_ddim: eta_ddim.or(rec_eta).unwrap_or(0.0),
            from_model,
        }
    }

    /// Whether `other` samples alike: the same sampler, steps, spacing and DDIM eta (wherever
    /// each came from).
    pub fn samples_like(&self, other: &Self) -> bool {
        (self.sampler, self.steps, self.spacing, self.eta_ddim)
            == (other.sampler, other.steps, other.spacing, other.eta_ddim)
    }

    /// The chain in words, e.g. `ddim, 4 steps, trailing` (with `, eta_ddim E` for a DDIM whose
    /// eta is not 0 or came from the model).
    pub fn describe(&self) -> String {
        use crate::options::eval::flag_name;
        let steps = match self.steps {
            None => "all steps".to_string(),
            Some(1) => "1 step".to_string(),
            Some(s) => format!("{s} steps"),
        };
        let eta = if self.sampler == SamplerKind::Ddim
            && (self.eta_ddim != 0.0 || self.from_model.contains(&"--eta-ddim"))
        {
            format!(", eta_ddim {}", self.eta_ddim)
        } else {
            String::new()
        };
        format!("{}, {steps}, {}{eta}", flag_name(&self.sampler), flag_name(&self.spacing))
    }

    /// The fields taken from the model's record, without their dashes (`sampler, spacing`).
    pub fn recorded_fields(&self) -> String {
        self.from_model.iter().map(|f| f.trim_start_matches("--")).collect::<Vec<_>>().join(", ")
    }

    /// The stderr line when any field came from the model, e.g. `sampler: ddim, 4 steps,
    /// trailing (recorded in the model; --sampler/--steps/--spacing override)`; `None` when
    /// every field came from a flag or a default.
    pub fn note(&self) -> Option<String> {
        if self.from_model.is_empty() {
            return None;
        }
        let all = ["--sampler", "--steps", "--spacing"].iter().all(|f| self.from_model.contains(f));
        let what = if all {
            "recorded in the model".to_string()
        } else {
            format!("{} recorded in the model", self.recorded_fields())
        };
        let verb = if self.from_model.len() == 1 { "overrides" } else { "override" };
        Some(format!("sampler: {} ({what}; {} {verb})", self.describe(), self.from_model.join("/")))
    }
}

/// The bytes of the model file `bytes` with its recorded sampler replaced by `sampling`
/// (`None` removes it). Only the `dmc` metadata changes: every tensor keeps its dtype and
/// bytes. The result is parsed and validated before it is returned, so a bad record never
/// reaches a file.
pub fn with_sampling(bytes: &[u8], sampling: Option<&SamplingMeta>) -> Result<Vec<u8>> {
    // the whole model is checked first: a file that does not load is not rewritten
    super::ModelFile::from_bytes(bytes)?;
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("checked by from_bytes")) as usize;
    let mut header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n])
        .map_err(|e| Error::model(format!("header is not valid JSON: {e}")))?;
    let info = header
        .get_mut("__metadata__")
        .and_then(|m| m.as_object_mut())
        .ok_or_else(|| Error::model("header has no __metadata__"))?;
    let text = info.get(super::META_KEY).and_then(|v| v.as_str()).unwrap_or_default();
    let mut meta: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| Error::model(format!("`{}` metadata is not valid JSON: {e}", super::META_KEY)))?;
    let obj = meta.as_object_mut().ok_or_else(|| Error::model("`dmc` metadata is not an object"))?;
    match sampling {
        Some(s) => {
            obj.insert("sampling".into(), serde_json::to_value(s).map_err(|e| Error::model(e.to_string()))?);
        }
        None => {
            obj.remove("sampling");
        }
    }
    info.insert(super::META_KEY.into(), serde_json::Value::String(meta.to_string()));
    let mut text = serde_json::to_string(&header).map_err(|e| Error::model(e.to_string()))?;
    // the data start 8-byte aligned, as the safetensors writer leaves them
    while (8 + text.len()) % 8 != 0 {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend((text.len() as u64).to_le_bytes());
    out.extend(text.as_bytes());
    out.extend(&bytes[8 + n..]);
    super::ModelFile::from_bytes(&out)?;
    Ok(out)
}
