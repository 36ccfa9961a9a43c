//! Shared by the drive examples: one evaluation of a model file, as `dmc eval` runs it, and a
//! rate column.
// Each example uses its own part of this module.
#![allow(dead_code)]
use dmc::eval::{evaluate, EvalOptions, EvalReport};
use dmc::model::ModelFile;
use dmc::nn::Denoiser;
use dmc::sampler::{CpuBackend, Method};
use dmc::task::Task;

/// `model` under `method` (guidance scale `eta`) on `scenes` held-out scenes of `task` (those
/// of `dmc eval`, or of `--held-out-seed` when given): 100 DDPM steps, 6 samples per feasible
/// mode, no reference row.
pub fn eval_model(
    model: &str,
    method: Method,
    eta: f64,
    scenes: usize,
    held_out_seed: Option<u64>,
    task: &dyn Task,
) -> EvalReport {
    let m = ModelFile::load(model).unwrap().model;
    let net = Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap();
    let mut backend = CpuBackend::new(net, None).unwrap();
    let o = EvalOptions {
        method,
        guidance_scale: eta,
        steps: Some(100),
        per_mode: 6,
        scenes,
        reference: false,
        ..EvalOptions::default()
    };
    let o = EvalOptions { held_out_seed: held_out_seed.unwrap_or(o.held_out_seed), ..o };
    evaluate(&m, task, &mut backend, &o).unwrap()
}

/// `k / n` of `rows` for which `f` holds, as a percentage with the count, or `-` for none.
pub fn rate<R>(rows: &[&R], f: impl Fn(&R) -> bool) -> String {
    let n = rows.len();
    if n == 0 {
        return format!("{:>14}", "-");
    }
    let k = rows.iter().filter(|r| f(r)).count();
    format!("{:>6.1}% ({:>4})", 100.0 * k as f64 / n as f64, n)
}

/// One scored sample of an [`EvalReport`] on a drive task.
pub struct DriveSample {
    /// Its held-out row (scene).
    pub row: usize,
    /// The requested mode.
    pub requested: u32,
    /// The row's reference mode.
    pub reference: u32,
    /// The row's scene, regenerated.
    pub scene: dmc::task::drive::scene::Scene,
    /// The sample's controls (read back from states for the `drive-states` tasks).
    pub controls: Vec<f32>,
    /// Its outcome against the scene.
    pub outcome: dmc::task::drive::Outcome,
}

/// The samples of `r` with their scenes, controls and outcomes; `states`: the samples are
/// `drive-states` samples.
pub fn drive_samples(r: &EvalReport, states: bool) -> Vec<DriveSample> {
    use dmc::task::drive::dynamics::controls_of_states;
    use dmc::task::drive::{outcome, scene_of};
    let (held, d) = (&r.held_out, r.held_out.dim);
    let scene_rows = r.scene_rows.as_ref().unwrap();
    r.samples
        .chunks_exact(d)
        .zip(&r.requested)
        .zip(scene_rows)
        .map(|((x, &requested), &row)| {
            let ctx = held.row_context(row);
            let v0 = ctx.extra("v0").unwrap()[0] as f64;
            let scene = scene_of(held, row).unwrap();
            let controls: Vec<f32> = if states {
                controls_of_states(x, v0).iter().map(|&v| v as f32).collect()
            } else {
                x.to_vec()
            };
            let outcome = outcome(&controls, v0, &scene, ctx.extra("ref_xy").unwrap());
            DriveSample { row, requested, reference: held.labels[row], scene, controls, outcome }
        })
        .collect()
}
