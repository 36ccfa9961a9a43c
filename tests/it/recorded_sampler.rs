//! Models carry their sampler: the `sampling` metadata's round trip, its validation (each bad
//! value refused naming its key), the precedence flag > model > built-in default per field in
//! the library's request building, and the CLI's stderr line, `dmc train --record-sampler` and
//! `dmc record-sampler`.

use crate::common::cli::{dmc, ok};
use clap::Parser;
use dmc::model::{random_model, with_sampling, ModelFile, SamplingMeta, WeightDtype};
use dmc::nn::{ArchConfig, MlpConfig};
use dmc::options::SampleCommandLine;
use dmc::process::SamplerKind;
use dmc::schedule::Spacing;

fn small() -> ModelFile {
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 8,
        blocks: 1,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    });
    random_model(arch, 2, 3)
}

/// `bytes` with the `dmc` metadata's `sampling` set to `v` as it is, unchecked (what a file
/// written by another tool may hold).
fn patched(bytes: &[u8], v: serde_json::Value) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let mut meta: serde_json::Value =
        serde_json::from_str(header["__metadata__"]["dmc"].as_str().unwrap()).unwrap();
    meta["sampling"] = v;
    header["__metadata__"]["dmc"] = meta.to_string().into();
    let mut text = header.to_string();
    while (8 + text.len()) % 8 != 0 {
        text.push(' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend(text.as_bytes());
    out.extend(&bytes[8 + n..]);
    out
}

#[test]
fn the_record_round_trips_and_a_model_without_one_reads_as_before() {
    let mut m = small();
    let plain = m.to_bytes(WeightDtype::F32).unwrap();
    let text = String::from_utf8_lossy(&plain[8..200]).into_owned();
    assert!(!plain.windows(8).any(|w| w == b"sampling"), "a model without a record grew the key: {text}");
    assert_eq!(ModelFile::from_bytes(&plain).unwrap().model.meta.sampling, None);
    m.meta.sampling = Some(SamplingMeta {
        sampler: Some(SamplerKind::DpmPp2m),
        steps: Some(50),
        spacing: Some(Spacing::Trailing),
        eta_ddim: None,
    });
    m.meta.distilled_steps = Some(50);
    let bytes = m.to_bytes(WeightDtype::F32).unwrap();
    let back = ModelFile::from_bytes(&bytes).unwrap().model;
    assert_eq!(back, m);
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let meta: serde_json::Value =
        serde_json::from_str(header["__metadata__"]["dmc"].as_str().unwrap()).unwrap();
    assert_eq!(
        meta["sampling"],
        serde_json::json!({"sampler": "dpm++2m", "steps": 50, "spacing": "trailing"})
    );
    assert_eq!(meta["distilled_steps"], 50);

    // with_sampling changes the record only: the same tensors, byte for byte
    let ddim = SamplingMeta::parse_spec("x", "ddim:4:leading").unwrap();
    let out = with_sampling(&plain, Some(&ddim)).unwrap();
    let got = ModelFile::from_bytes(&out).unwrap().model;
    assert_eq!(got.meta.sampling.as_ref(), Some(&ddim));
    assert_eq!(got.weights, ModelFile::from_bytes(&plain).unwrap().model.weights);
    let m_out = u64::from_le_bytes(out[..8].try_into().unwrap()) as usize;
    assert_eq!(&out[8 + m_out..], &plain[8 + n_of(&plain)..], "the tensor bytes changed");
    let cleared = with_sampling(&out, None).unwrap();
    assert_eq!(ModelFile::from_bytes(&cleared).unwrap().model.meta.sampling, None);
}

fn n_of(bytes: &[u8]) -> usize {
    u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize
}

#[test]
fn bad_records_are_refused_naming_the_key() {
    let plain = small().to_bytes(WeightDtype::F32).unwrap();
    let cases = [
        (serde_json::json!({"sampler": "euler", "steps": 10}), "sampling.sampler", "euler"),
        (serde_json::json!({"sampler": "ddim", "steps": 0}), "sampling.steps", "1..=1000"),
        (serde_json::json!({"sampler": "ddim", "steps": 1001}), "sampling.steps", "1001"),
        (serde_json::json!({"steps": -3}), "sampling.steps", "-3"),
        (serde_json::json!({"steps": 4, "spacing": "middle"}), "sampling.spacing", "middle"),
        (serde_json::json!({"sampler": "ddim", "eta_ddim": 2.0}), "sampling.eta_ddim", "[0, 1]"),
        (serde_json::json!({"sampler": "ddpm", "eta_ddim": 0.5}), "sampling.eta_ddim", "ddpm"),
        (serde_json::json!({"sampler": "ddim", "step": 4}), "sampling.step", "not a known key"),
        (serde_json::json!({}), "sampling", "empty"),
        (serde_json::json!("ddim"), "sampling", "JSON object"),
    ];
    for (v, key, what) in cases {
        let e = ModelFile::from_bytes(&patched(&plain, v.clone())).unwrap_err().to_string();
        assert!(e.contains(key) && e.contains(what), "{v}: {e}");
        assert!(!e.contains('\n'), "{e}");
    }
    let mut m = small();
    m.meta.distilled_steps = Some(0);
    let e = m.to_bytes(WeightDtype::F32).unwrap_err().to_string();
    assert!(e.contains("distilled_steps"), "{e}");
    // a valid record passes through the same path
    let good = patched(&plain, serde_json::json!({"sampler": "ddim", "steps": 4, "eta_ddim": 0.0}));
    assert_eq!(ModelFile::from_bytes(&good).unwrap().model.meta.sampling.unwrap().steps, Some(4));
    for (spec, what) in
        [("ddim", "SAMPLER:STEPS"), ("euler:4", "euler"), ("ddim:0", "steps"), ("ddim:4:x", "x")]
    {
        let e = SamplingMeta::parse_spec("--record-sampler", spec).unwrap_err().to_string();
        assert!(e.contains("--record-sampler") && e.contains(what), "{spec}: {e}");
    }
}

/// The request the library builds from `dmc sample`'s flags `args` on `model`.
fn request(model: &ModelFile, args: &[&str]) -> dmc::sampler::Request {
    SampleCommandLine::try_parse_from(args).unwrap().flags.request(model).unwrap()
}

#[test]
fn flags_beat_the_model_which_beats_the_defaults_field_by_field() {
    let mut m = small();
    let none = request(&m, &[]);
    assert_eq!(
        (none.sampler, none.steps, none.spacing, none.eta_ddim),
        (SamplerKind::Ddpm, None, Spacing::Trailing, 0.0)
    );
    m.meta.sampling = Some(SamplingMeta {
        sampler: Some(SamplerKind::Ddim),
        steps: Some(8),
        spacing: Some(Spacing::Leading),
        eta_ddim: Some(0.5),
    });
    let r = request(&m, &[]);
    assert_eq!(
        (r.sampler, r.steps, r.spacing, r.eta_ddim),
        (SamplerKind::Ddim, Some(8), Spacing::Leading, 0.5)
    );
    let r = request(&m, &["--steps", "3"]);
    assert_eq!(
        (r.sampler, r.steps, r.spacing, r.eta_ddim),
        (SamplerKind::Ddim, Some(3), Spacing::Leading, 0.5)
    );
    let r = request(&m, &["--spacing", "linspace"]);
    assert_eq!((r.sampler, r.steps, r.spacing), (SamplerKind::Ddim, Some(8), Spacing::Linspace));
    let r = request(&m, &["--eta-ddim", "1"]);
    assert_eq!((r.sampler, r.eta_ddim), (SamplerKind::Ddim, 1.0));
    // another sampler from a flag keeps the recorded steps and spacing, not ddim's eta
    let r = request(&m, &["--sampler", "dpm++2m"]);
    assert_eq!(
        (r.sampler, r.steps, r.spacing, r.eta_ddim),
        (SamplerKind::DpmPp2m, Some(8), Spacing::Leading, 0.0)
    );
    let all = ["--sampler", "ddpm", "--steps", "5", "--spacing", "trailing", "--eta-ddim", "0"];
    let r = request(&m, &all);
    assert_eq!(
        (r.sampler, r.steps, r.spacing, r.eta_ddim),
        (SamplerKind::Ddpm, Some(5), Spacing::Trailing, 0.0)
    );
    // a partial record: the missing fields are the defaults
    m.meta.sampling = Some(SamplingMeta { steps: Some(20), ..Default::default() });
    let r = request(&m, &[]);
    assert_eq!((r.sampler, r.steps, r.spacing), (SamplerKind::Ddpm, Some(20), Spacing::Trailing));

    // the note names the fields the model gave
    let flags = |a: &[&str]| SampleCommandLine::try_parse_from(a).unwrap().flags.chain;
    m.meta.sampling = Some(SamplingMeta::parse_spec("x", "dpm++2m:50:trailing").unwrap());
    assert_eq!(
        flags(&[]).resolve(&m).note().as_deref(),
        Some("sampler: dpm++2m, 50 steps, trailing (recorded in the model; --sampler/--steps/--spacing override)")
    );
    assert_eq!(
        flags(&["--sampler", "ddim", "--spacing", "leading"]).resolve(&m).note().as_deref(),
        Some("sampler: ddim, 50 steps, leading (steps recorded in the model; --steps overrides)")
    );
    assert_eq!(
        flags(&["--sampler", "ddim", "--steps", "4", "--spacing", "leading"]).resolve(&m).note(),
        None
    );
    m.meta.sampling = None;
    assert_eq!(flags(&[]).resolve(&m).note(), None);
}

#[test]
fn the_cli_records_takes_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    ok(
        &[
            "init",
            "--arch",
            "mlp",
            "--dim",
            "2",
            "--hidden",
            "8",
            "--blocks",
            "1",
            "--modes",
            "4",
            "--train-steps",
            "100",
            "-o",
            "m.safetensors",
        ],
        p,
    );
    let before = std::fs::read(p.join("m.safetensors")).unwrap();
    // refused records: usage errors, one line, the file untouched
    for (spec, what) in [("ddim:101", "1..=100"), ("euler:4", "euler"), ("ddim:0", "steps")] {
        let (code, _, err) = dmc(&["record-sampler", "m.safetensors", spec], p);
        assert_eq!(code, 2, "{spec}: {err}");
        assert!(err.contains(what) && err.trim().lines().count() == 1, "{spec}: {err}");
    }
    assert_eq!(std::fs::read(p.join("m.safetensors")).unwrap(), before);
    ok(&["record-sampler", "m.safetensors", "ddim:10:trailing", "-o", "r.safetensors"], p);
    assert_eq!(std::fs::read(p.join("m.safetensors")).unwrap(), before, "-o must leave the model alone");

    let (code, _, err) =
        dmc(&["sample", "--model", "r.safetensors", "-n", "3", "--backend", "cpu", "-o", "a.safetensors"], p);
    assert_eq!(code, 0, "{err}");
    let line =
        "sampler: ddim, 10 steps, trailing (recorded in the model; --sampler/--steps/--spacing override)";
    assert_eq!(err.lines().filter(|l| *l == line).count(), 1, "{err}");
    let bytes = std::fs::read(p.join("a.safetensors")).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let req: serde_json::Value =
        serde_json::from_str(&header.metadata().as_ref().unwrap()["request"]).unwrap();
    assert_eq!((req["sampler"].as_str(), req["steps"].as_u64()), (Some("ddim"), Some(10)));
    // the same flags by hand: the same bytes, and no line
    let args = ["--sampler", "ddim", "--steps", "10", "--spacing", "trailing"];
    let mut full =
        vec!["sample", "--model", "m.safetensors", "-n", "3", "--backend", "cpu", "-o", "b.safetensors"];
    full.extend(args);
    let (code, _, err) = dmc(&full, p);
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("recorded in the model"), "{err}");
    let samples = |f: &str| {
        let b = std::fs::read(p.join(f)).unwrap();
        let st = safetensors::SafeTensors::deserialize(&b).unwrap();
        st.tensor("samples").unwrap().data().to_vec()
    };
    assert_eq!(samples("a.safetensors"), samples("b.safetensors"));
    // a flag overrides its field only
    let (code, _, err) = dmc(
        &[
            "sample",
            "--model",
            "r.safetensors",
            "-n",
            "3",
            "--steps",
            "5",
            "--backend",
            "cpu",
            "-o",
            "c.safetensors",
        ],
        p,
    );
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("sampler: ddim, 5 steps, trailing (sampler, spacing recorded in the model; --sampler/--spacing override)"), "{err}");

    // dmc bench takes it per model and says so, naming the model
    let (code, out, err) = dmc(
        &[
            "bench",
            "--task",
            "toy2d",
            "--coupled",
            "r.safetensors",
            "--per-mode",
            "4",
            "--held-out",
            "16",
            "--backend",
            "cpu",
        ],
        p,
    );
    assert_eq!(code, 0, "{err}");
    assert!(err.contains(&format!("r.safetensors: {line}")), "{err}");
    assert!(out.contains("seed 0, 10 steps"), "{out}");

    // dmc train records it; a record that cannot fit the schedule is refused before training
    let train =
        ["train", "--task", "toy2d", "--steps", "2", "--batch-size", "8", "--train-steps", "50", "-n", "64"];
    let mut bad = train.to_vec();
    bad.extend(["--record-sampler", "dpm++2m:60", "-o", "t.safetensors"]);
    let (code, _, err) = dmc(&bad, p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--record-sampler") && err.contains("1..=50"), "{err}");
    assert!(!p.join("t.safetensors").exists());
    let mut good = train.to_vec();
    good.extend(["--record-sampler", "dpm++2m:20", "-o", "t.safetensors"]);
    ok(&good, p);
    let t = ModelFile::load(p.join("t.safetensors")).unwrap().model;
    assert_eq!(
        t.meta.sampling,
        Some(SamplingMeta { sampler: Some(SamplerKind::DpmPp2m), steps: Some(20), ..Default::default() })
    );
    let (code, out, err) = dmc(
        &[
            "eval",
            "--model",
            "t.safetensors",
            "--task",
            "toy2d",
            "--per-mode",
            "4",
            "--held-out",
            "16",
            "--backend",
            "cpu",
        ],
        p,
    );
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("sampler: dpm++2m, 20 steps, trailing (sampler, steps recorded in the model; --sampler/--steps override)"), "{err}");
    assert!(out.contains("dpm++2m"), "{out}");
}

/// Without `--record-sampler` a recipe's own coupled model records the recipe's sampler (toy2d:
/// `dpm++2m:50:trailing`, the embedded model's); a baseline, another prediction type or another
/// T records none (not measured), and `--record-sampler none` records none.
#[test]
fn the_recipes_own_model_records_the_recipes_sampler() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let sampling = |extra: &[&str]| {
        let mut args = vec!["train", "--task", "toy2d", "--steps", "2", "--batch-size", "8", "-n", "64"];
        args.extend(extra);
        args.extend(["-o", "r.safetensors"]);
        ok(&args, p);
        ModelFile::load(p.join("r.safetensors")).unwrap().model.meta.sampling
    };
    let recipe = SamplingMeta {
        sampler: Some(SamplerKind::DpmPp2m),
        steps: Some(50),
        spacing: Some(Spacing::Trailing),
        ..Default::default()
    };
    assert_eq!(sampling(&[]), Some(recipe));
    assert_eq!(sampling(&["--record-sampler", "none"]), None);
    assert_eq!(sampling(&["--objective", "unimodal"]), None);
    assert_eq!(sampling(&["--prediction", "x0"]), None);
    assert_eq!(sampling(&["--train-steps", "100"]), None);
    assert_eq!(sampling(&["--record-sampler", "ddim:8"]).and_then(|s| s.steps), Some(8));
}
