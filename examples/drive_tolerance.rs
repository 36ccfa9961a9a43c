//! How precise must a drive sample be to stay on the road? Perturb held-out futures (the data's
//! own, 0% off-road) by noise measured in the units the network denoises in (each coordinate
//! divided by its standard deviation over the training data, the `standard` normaliser) and
//! score them with the task's metrics: `cargo run --release --example drive_tolerance [ROWS]`.
//!
//! Two kinds of error: `white` adds independent noise of scale s to every coordinate (a
//! residual the network leaves in each control), `yaw-bias` adds one draw of scale s to all 80
//! yaw rates of a path (a heading drift), `accel-bias` the same to the 80 accelerations.
//!
//! With a model (`... drive_tolerance ROWS MODEL`) it then measures where the model's own error
//! lies: each held-out future is noised to step t of its mode's coupled process and denoised in
//! one network call; the clean estimates `xhat_0` are scored as samples (at small t an exact
//! denoiser returns the future itself, 0% off-road).
use dmc::model::{ModelFile, Normalizer};
use dmc::nn::{Denoiser, Extra};
use dmc::process::noise_to;
use dmc::rng::PhiloxStream;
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
    for kind in ["white", "yaw-bias", "accel-bias"] {
        for s in [0.0f32, 0.01, 0.02, 0.05, 0.1, 0.2] {
            let mut x = held.x.clone();
            for row in x.chunks_exact_mut(d) {
                let (ba, bw) = (rng.normal() as f32, rng.normal() as f32);
                for (j, v) in row.iter_mut().enumerate() {
                    let z = match kind {
                        "white" => rng.normal() as f32,
                        "yaw-bias" if j % 2 == 1 => bw,
                        "accel-bias" if j % 2 == 0 => ba,
                        _ => 0.0,
                    };
                    *v += s * norm.scale[j] * z;
                }
            }
            let m = task.score(&Samples { x: &x, requested: &held.labels, scenes: Some(&scenes) }, &held).unwrap();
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
    let (mm, c, ctx) = held.ctx.as_ref().expect("drive has context");
    let mask = held.ctx_mask.as_ref().expect("drive has a context mask");
    println!("\none-step denoising by {path} ({} prediction)", m.meta.prediction.name());
    println!("{:>5} {:>9} {:>9} {:>9} {:>12}", "t", "off-road", "collision", "accuracy", "rms err (n)");
    for t in [1usize, 5, 10, 20, 50, 100, 200, 400, 700] {
        let mut out = vec![0f32; held.x.len()];
        let mut err2 = 0f64;
        for r in 0..rows {
            let (l, sigma) = (held.labels[r] as usize, m.prior.sigmas[held.labels[r] as usize]);
            let mut x0 = held.x[r * d..(r + 1) * d].to_vec();
            m.normalizer.normalize_row(&mut x0);
            let eps: Vec<f32> = (0..d).map(|_| rng.normal() as f32).collect();
            let mut xt = vec![0f32; d];
            noise_to(&sched, t, &x0, m.prior.mean(l), sigma, &eps, &mut xt);
            let scene = net.encode_context(&ctx[r * mm * c..(r + 1) * mm * c], &mask[r * mm..(r + 1) * mm], *mm).unwrap();
            let extra = Extra { ctx: Some(&scene), ..Extra::default() };
            let mut f = net.forward_batch(&xt, 1, t, &extra);
            if let Some(conv) = m.meta.prediction.to_x0(&sched, t) {
                conv.apply(&xt, m.prior.mean(l), sigma, &mut f);
            }
            err2 += f.iter().zip(&x0).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>();
            m.normalizer.denormalize_row(&mut f);
            out[r * d..(r + 1) * d].copy_from_slice(&f);
        }
        let s = task.score(&Samples { x: &out, requested: &held.labels, scenes: Some(&scenes) }, &held).unwrap();
        println!(
            "{t:>5} {:>8.1}% {:>8.1}% {:>9.3} {:>12.4}",
            100.0 * s.extra["offroad_rate"],
            100.0 * s.extra["collision_rate"],
            s.accuracy,
            (err2 / (rows * d) as f64).sqrt()
        );
    }
}
