//! Classifier-free guidance on the CPU engine.

use dmc::model::random_model;
use dmc::nn::{ArchConfig, Denoiser, MlpConfig};
use dmc::sampler::{CpuBackend, Method, ModelSpec, Modes, Request, Sampler};

fn run(m: &dmc::model::ModelFile, method: Method, scale: f64) -> (Vec<f32>, u64) {
    let spec = ModelSpec::from_model(m).unwrap();
    let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), None).unwrap();
    let mut req = Request::new(Modes::Counts(vec![70, 0, 90]));
    req.method = method;
    req.guidance_scale = scale;
    req.steps = Some(8);
    req.seed = 21;
    req.batch_size = 100;
    let mut out = Vec::new();
    let s = Sampler::new(&spec, &mut b)
        .run(
            &req,
            &mut |blk| {
                out.extend_from_slice(blk.samples);
                Ok(())
            },
            &mut |_| {},
        )
        .unwrap();
    (out, s.forward_rows)
}

fn conditional_model() -> dmc::model::ModelFile {
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 3,
        hidden: 16,
        blocks: 2,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: Some(3),
    });
    random_model(arch, 3, 9)
}

#[test]
fn cfg_scale_one_is_the_conditional_model_and_zero_the_unconditional_bitwise() {
    let m = conditional_model();
    let (cond, f_cond) = run(&m, Method::Conditional, 1.0);
    let (cfg1, f_cfg) = run(&m, Method::Cfg, 1.0);
    assert!(cfg1 == cond, "lambda = 1 differs from the conditional model");
    let (uncond, _) = run(&m, Method::Unimodal, 1.0);
    let (cfg0, _) = run(&m, Method::Cfg, 0.0);
    assert!(cfg0 == uncond, "lambda = 0 differs from the null-label model");
    assert!(cond != uncond, "labels must matter");
    let (cfg3, _) = run(&m, Method::Cfg, 3.0);
    assert!(cfg3 != cond && cfg3.iter().all(|v| v.is_finite()));
    // cost accounting: CFG evaluates 2 rows per trajectory per step
    assert_eq!(f_cond, 160 * 8);
    assert_eq!(f_cfg, 2 * f_cond);
}

#[test]
fn cfg_needs_a_conditional_model() {
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 3,
        hidden: 8,
        blocks: 1,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    });
    let m = random_model(arch, 3, 1);
    let spec = ModelSpec::from_model(&m).unwrap();
    let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), None).unwrap();
    let mut req = Request::new(Modes::Counts(vec![1, 1, 1]));
    req.method = Method::Cfg;
    let e = Sampler::new(&spec, &mut b).run(&req, &mut |_| Ok(()), &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("conditional model"), "{e}");
    assert_eq!(e.exit_code(), 2);
}
