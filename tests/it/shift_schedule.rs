//! The mode shift's schedule (`--shift-schedule eta|revert`): stored in the model's schedule
//! metadata (absent for the paper's `eta`, so older files read and write as before), read back
//! by every command, and used by the sampler.

use crate::common::cli::{dmc, ok};
use dmc::model::{random_model, ModelFile, WeightDtype};
use dmc::nn::{ArchConfig, MlpConfig};
use dmc::schedule::ShiftKind;

fn tiny_arch() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 8,
        blocks: 1,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    })
}

#[test]
fn eta_files_carry_no_shift_key_and_revert_files_round_trip() {
    let m = random_model(tiny_arch(), 4, 3);
    assert_eq!(m.meta.schedule.shift, ShiftKind::Eta);
    let json = serde_json::to_string(&m.meta).unwrap();
    assert!(!json.contains("shift"), "an eta model's metadata is as before: {json}");
    let mut r = m.clone();
    r.meta.schedule.shift = ShiftKind::Revert;
    let bytes = r.to_bytes(WeightDtype::F32).unwrap();
    let back = ModelFile::from_bytes(&bytes).unwrap().model;
    assert_eq!(back.meta.schedule.shift, ShiftKind::Revert);
    assert_eq!(back.meta.schedule.build().unwrap().shift(), ShiftKind::Revert);
    // an unknown value is named
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["schedule"]["shift"] = "linear".into();
    let e = serde_json::from_value::<dmc::model::ModelMeta>(v).unwrap_err().to_string();
    assert!(e.contains("linear") && e.contains("revert"), "{e}");
}

#[test]
fn cli_init_train_and_sample_use_the_shift_schedule() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let read = |f: &str| ModelFile::load(p.join(f)).unwrap().model.meta.schedule.shift;
    let init = |more: &[&str], out: &str| {
        let mut args = vec!["init", "--arch", "mlp", "--dim", "2", "--hidden", "8", "--blocks", "1"];
        args.extend(["--modes", "3", "--delta", "4", "--seed", "5", "-o", out]);
        args.extend(more);
        ok(&args, p)
    };
    init(&[], "e.safetensors");
    init(&["--shift-schedule", "revert"], "r.safetensors");
    assert_eq!((read("e.safetensors"), read("r.safetensors")), (ShiftKind::Eta, ShiftKind::Revert));
    // the same weights and prior: only the shift differs, and the sampler follows it
    let sample = |model: &str, out: &str| {
        ok(&["sample", "--model", model, "--mode", "all", "-n", "6", "--steps", "10", "-o", out], p);
        std::fs::read(p.join(out)).unwrap()
    };
    let (a, b) = (sample("e.safetensors", "e.npy"), sample("r.safetensors", "r.npy"));
    assert_eq!(a.len(), b.len());
    assert_ne!(a, b, "a revert model must not sample as the eta model does");
    assert_eq!(b, sample("r.safetensors", "r2.npy"), "sampling is deterministic");
    // training stores it, and the recipe's own when the flag is left out (toy2d: revert)
    let train = |more: &[&str], out: &str| {
        let mut args = vec!["train", "--task", "toy2d", "-n", "400", "--hidden", "16", "--blocks", "1"];
        args.extend(["--steps", "4", "--batch-size", "32", "-o", out]);
        args.extend(more);
        ok(&args, p)
    };
    train(&["--shift-schedule", "eta"], "te.safetensors");
    train(&[], "tr.safetensors");
    assert_eq!((read("te.safetensors"), read("tr.safetensors")), (ShiftKind::Eta, ShiftKind::Revert));
    assert_eq!(dmc::train::recipe::recipe("toy2d").unwrap().shift, ShiftKind::Revert);
    // a bad value is a usage error that names the choices, and writes nothing
    let mut bad = vec!["init", "--arch", "mlp", "--dim", "2", "--modes", "2"];
    bad.extend(["--shift-schedule", "cosine", "-o", "b.safetensors"]);
    let (code, _, err) = dmc(&bad, p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cosine") && err.contains("revert"), "{err}");
    assert!(!p.join("b.safetensors").exists());
}
