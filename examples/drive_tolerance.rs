//! How precise must a drive sample be to stay on the road? Perturb held-out futures (the data's
//! own, 0% off-road) by noise measured in the units the network denoises in (each coordinate
//! divided by its standard deviation over the training data, the `standard` normaliser) and
//! score them with the task's metrics: `cargo run --release --example drive_tolerance [ROWS]`.
//!
//! Two kinds of error: `white` adds independent noise of scale s to every coordinate (a
//! residual the network leaves in each control), `yaw-bias` adds one draw of scale s to all 80
//! yaw rates of a path (a heading drift), `accel-bias` the same to the 80 accelerations. The
//! `state-white`, `heading-bias` and `speed-bias` rows do the same to the path's states (speed
//! and heading after each step, as the rollout gives them), normalised over the training data's
//! states, and read the controls back by differencing.
//!
//! With a model (`... drive_tolerance ROWS MODEL`) it then measures where the model's own error
//! lies: each held-out future is noised to step t of its mode's coupled process and denoised in
//! one network call; the clean estimates `xhat_0` are scored as samples (at small t an exact
//! denoiser returns the future itself, 0% off-road). Its last column is the part of the error
//! that moves a path most: the mean error over the 80 yaw rates (drive) or headings
//! (drive-states) of a path, in normalised units, rms over the futures (the `yaw-bias` and
//! `heading-bias` rows above are that error alone).
use dmc::model::{ModelFile, Normalizer};
use dmc::nn::{Denoiser, Extra};
use dmc::process::noise_to;
use dmc::rng::PhiloxStream;
use dmc::task::drive::dynamics::{rollout, DT};
use dmc::task::{Drive, Samples, Task};

fn main() {
    let rows: usize = std::env::args().nth(1).map(|s| s.parse().expect("ROWS: a count")).unwrap_or(600);
    let model = std::env::args().nth(2);
    let task = Drive::default();
    let train = task.generate(20_000, 0).unwrap();
    let norm = Normalizer::fit_standard(&train.x, train.dim).unwrap();
    let held = task.generate(rows, 7).unwrap();
    let d = held.dim;
    let scenes: Vec<usize> = (0..rows).collect();
    let mut rng = PhiloxStream::new(11, 0);
    println!("{rows} held-out futures (seed 7), noise in normalised units");
    println!("{:<11} {:>6} {:>9} {:>9} {:>9}", "kind", "s", "off-road", "collision", "accuracy");
    // The same errors on the states (speed, heading after each step), the controls' running sums.
    let v0s: Vec<f64> = held.extra["v0"].1.iter().map(|&v| v as f64).collect();
    let train_v0: Vec<f64> = train.extra["v0"].1.iter().map(|&v| v as f64).collect();
    let states_of = |x: &[f32], v0: f64| -> Vec<f32> {
        rollout(x, v0).iter().skip(1).flat_map(|s| [s.v as f32, s.theta as f32]).collect()
    };
    let controls_of = |s: &[f32], v0: f64| -> Vec<f32> {
        let (mut v, mut th) = (v0, 0.0);
        s.chunks_exact(2)
            .flat_map(|c| {
                let out = [((c[0] as f64 - v) / DT) as f32, ((c[1] as f64 - th) / DT) as f32];
                (v, th) = (c[0] as f64, c[1] as f64);
                out
            })
            .collect()
    };
    let train_states: Vec<f32> =
        train.x.chunks_exact(d).zip(&train_v0).flat_map(|(x, &v0)| states_of(x, v0)).collect();
    let snorm = Normalizer::fit_standard(&train_states, d).unwrap();
    for kind in ["white", "yaw-bias", "accel-bias", "state-white", "heading-bias", "speed-bias"] {
        let on_states = matches!(kind, "state-white" | "heading-bias" | "speed-bias");
        let scale = if on_states { &snorm.scale } else { &norm.scale };
        for s in [0.0f32, 0.01, 0.02, 0.05, 0.1, 0.2] {
            let mut x = held.x.clone();
            for (row, &v0) in x.chunks_exact_mut(d).zip(&v0s) {
                let (ba, bw) = (rng.normal() as f32, rng.normal() as f32);
                let mut y = if on_states { states_of(row, v0) } else { row.to_vec() };
                for (j, v) in y.iter_mut().enumerate() {
                    let z = match kind {
                        "white" | "state-white" => rng.normal() as f32,
                        "yaw-bias" | "heading-bias" if j % 2 == 1 => bw,
                        "accel-bias" | "speed-bias" if j % 2 == 0 => ba,
                        _ => 0.0,
                    };
                    *v += s * scale[j] * z;
                }
                if on_states {
                    y = controls_of(&y, v0);
                }
                row.copy_from_slice(&y);
            }
            let m = task
                .score(&Samples { x: &x, requested: &held.labels, scenes: Some(&scenes) }, &held)
                .unwrap();
            println!(
                "{kind:<11} {s:>6} {:>8.1}% {:>8.1}% {:>9.3}",
                100.0 * m.extra["offroad_rate"],
                100.0 * m.extra["collision_rate"],
                m.accuracy
            );
        }
    }
    let Some(path) = model else { return };
    let m = ModelFile::load(&path).unwrap().model;
    let net = Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap();
    let sched = m.meta.schedule.build().unwrap();
    // The model's own task (drive, drive-xy, drive-smooth or drive-states): the same scenes,
    // its sample.
    let task = dmc::task::task_by_name(m.meta.task.as_deref().unwrap_or("drive")).unwrap();
    let held = task.generate(rows, 7).unwrap();
    let (mm, c, ctx) = held.ctx.as_ref().expect("drive has context");
    let mask = held.ctx_mask.as_ref().expect("drive has a context mask");
    println!("\none-step denoising by {path} ({}, {} prediction)", task.name(), m.meta.prediction.name());
    println!(
        "{:>5} {:>9} {:>9} {:>9} {:>12} {:>12}",
        "t", "off-road", "collision", "accuracy", "rms err (n)", "heading bias"
    );
    // drive and drive-states interleave (acceleration or speed change, yaw rate or heading)
    let pairs = matches!(task.name(), "drive" | "drive-states");
    // each scene's context is encoded once and reused at every t
    let encoded: Vec<_> = (0..rows)
        .map(|r| {
            net.encode_context(&ctx[r * mm * c..(r + 1) * mm * c], &mask[r * mm..(r + 1) * mm], *mm).unwrap()
        })
        .collect();
    for t in [1usize, 5, 10, 20, 50, 100, 200, 400, 700] {
        let mut out = vec![0f32; held.x.len()];
        let (mut err2, mut bias2) = (0f64, 0f64);
        for r in 0..rows {
            let l = held.labels[r] as usize;
            let sigma = m.prior.sigmas[l];
            let mut x0 = held.x[r * d..(r + 1) * d].to_vec();
            m.normalizer.normalize_row(&mut x0);
            let eps: Vec<f32> = (0..d).map(|_| rng.normal() as f32).collect();
            let mut xt = vec![0f32; d];
            noise_to(&sched, t, &x0, m.prior.mean(l), sigma, &eps, &mut xt);
            let extra = Extra { ctx: Some(&encoded[r]), ..Extra::default() };
            let mut f = net.forward_batch(&xt, 1, t, &extra);
            if let Some(conv) = m.meta.prediction.to_x0(&sched, t, m.meta.sigma_data()) {
                conv.apply(&xt, m.prior.mean(l), sigma, &mut f);
            }
            err2 += f.iter().zip(&x0).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>();
            if pairs {
                let bias = (1..d).step_by(2).map(|j| (f[j] - x0[j]) as f64).sum::<f64>() / (d / 2) as f64;
                bias2 += bias * bias;
            }
            m.normalizer.denormalize_row(&mut f);
            out[r * d..(r + 1) * d].copy_from_slice(&f);
        }
        let s =
            task.score(&Samples { x: &out, requested: &held.labels, scenes: Some(&scenes) }, &held).unwrap();
        let bias = if pairs { format!("{:.4}", (bias2 / rows as f64).sqrt()) } else { "-".into() };
        println!(
            "{t:>5} {:>8.1}% {:>8.1}% {:>9.3} {:>12.4} {bias:>12}",
            100.0 * s.extra["offroad_rate"],
            100.0 * s.extra["collision_rate"],
            s.accuracy,
            (err2 / (rows * d) as f64).sqrt()
        );
    }
}
