//! Where along the reverse chain is a drive model's road-keeping made? Two models of the same
//! recipe that differ only in what their network predicts (say `x0` and `v`) share the prior,
//! the schedule and the normaliser, so one chain can switch networks mid-way: `UPPER` denoises
//! the moves from steps t > t_switch, `LOWER` the moves from t <= t_switch. Every chain of one
//! request draws the same noise (the sampler's Philox streams: seed 0, the sample's index), so
//! two lines differ only by the networks.
//!
//! `cargo run --release --example drive_hybrid -- A.safetensors B.safetensors [SCENES]` samples
//! the evaluation's requests (`dmc eval`'s held-out scenes, 6 samples per mode a scene allows,
//! DDPM over 100 trailing steps) with A above and B below each switch step, then the other way
//! round, and scores every line as `dmc eval` does (off-road and collision rates, ACC).
//! t_switch = 0 is the upper model alone, t_switch = 1000 the lower one.
use dmc::eval::{evaluate, EvalOptions};
use dmc::model::ModelFile;
use dmc::nn::{Denoiser, Extra};
use dmc::process::{reverse_step, ToX0};
use dmc::rng::{fill_normals, seed_key};
use dmc::sampler::{plan_of, CpuBackend, ModelSpec, Modes, Request};
use dmc::task::{task_by_name, Samples};
use rayon::prelude::*;

/// One model of the pair: its network and its conversion to `xhat_0` per move.
struct Net {
    name: String,
    net: Denoiser<f32>,
    to_x0: Option<Vec<ToX0>>,
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (a, b) = match (args.first(), args.get(1)) {
        (Some(a), Some(b)) => (a.clone(), b.clone()),
        _ => {
            eprintln!("usage: drive_hybrid A.safetensors B.safetensors [SCENES]");
            std::process::exit(2)
        }
    };
    let scenes: usize = args.get(2).map(|s| s.parse().expect("SCENES: a count")).unwrap_or(32);
    let (ma, mb) = (ModelFile::load(&a).unwrap().model, ModelFile::load(&b).unwrap().model);
    let (sa, sb) = (ModelSpec::from_model(&ma).unwrap(), ModelSpec::from_model(&mb).unwrap());
    assert!(
        sa.prior.means == sb.prior.means
            && sa.prior.sigmas == sb.prior.sigmas
            && sa.normalizer.scale == sb.normalizer.scale
            && sa.normalizer.shift == sb.normalizer.shift
            && ma.meta.schedule == mb.meta.schedule,
        "the two models must share the prior, the normaliser and the schedule"
    );
    let task = task_by_name(ma.meta.task.as_deref().unwrap_or("drive")).unwrap();
    // The evaluation's requests and held-out scenes, and the library's own line for A.
    let reference = {
        let net = Denoiser::<f32>::new(&ma.meta.arch, &ma.weights).unwrap();
        let mut backend = CpuBackend::new(net, None).unwrap();
        let o =
            EvalOptions { steps: Some(100), per_mode: 6, scenes, reference: false, ..EvalOptions::default() };
        evaluate(&ma, task.as_ref(), &mut backend, &o).unwrap()
    };
    let held = &reference.held_out;
    let rows = reference.scene_rows.clone().expect("drive has scenes");
    let requested = reference.requested.clone();
    let req = Request { steps: Some(100), ..Request::new(Modes::Counts(vec![1])) };
    let plan = plan_of(&sa, &req).unwrap();
    let net_of = |m: &ModelFile, s: &ModelSpec| Net {
        name: m.meta.prediction.name().to_string(),
        net: Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(),
        to_x0: s.prediction.plan_to_x0(&s.schedule, &plan, s.sigma_data),
    };
    let (na, nb) = (net_of(&ma, &sa), net_of(&mb, &sb));
    let d = sa.dim;
    let (mm, c, ctx) = held.ctx.as_ref().expect("drive has context");
    let mask = held.ctx_mask.as_ref().expect("drive has a context mask");
    // the samples of one scene are contiguous: (first sample, end, held-out row)
    let mut groups = Vec::new();
    for run in rows.chunk_by(|a, b| a == b) {
        let lo = groups.last().map_or(0, |&(_, hi, _)| hi);
        groups.push((lo, lo + run.len(), run[0]));
    }
    let key = seed_key(0);
    let chain = |upper: &Net, lower: &Net, t_switch: usize| -> Vec<f32> {
        let enc = |n: &Net, r: usize| {
            n.net
                .encode_context(&ctx[r * mm * c..(r + 1) * mm * c], &mask[r * mm..(r + 1) * mm], *mm)
                .unwrap()
        };
        let blocks: Vec<Vec<f32>> = groups
            .par_iter()
            .map(|&(lo, hi, r)| {
                let (cu, cl) = (enc(upper, r), enc(lower, r));
                let n = hi - lo;
                let mut x = vec![0f32; n * d];
                let mut z = vec![0f32; d];
                for k in 0..n {
                    let l = requested[lo + k] as usize;
                    fill_normals(key, 0, (lo + k) as u64, &mut z);
                    for j in 0..d {
                        x[k * d + j] = sa.prior.means[l * d + j] + sa.prior.sigmas[l] * z[j];
                    }
                }
                let mut next = vec![0f32; d];
                for (i, step) in plan.iter().enumerate() {
                    let (net, cx) = if step.t > t_switch { (upper, &cu) } else { (lower, &cl) };
                    let extra = Extra { ctx: Some(cx), ..Extra::default() };
                    let mut f = net.net.forward_batch(&x, n, step.t, &extra);
                    for k in 0..n {
                        let l = requested[lo + k] as usize;
                        let (mu, sigma) = (&sa.prior.means[l * d..(l + 1) * d], sa.prior.sigmas[l]);
                        let row = k * d..(k + 1) * d;
                        if let Some(conv) = &net.to_x0 {
                            conv[i].apply(&x[row.clone()], mu, sigma, &mut f[row.clone()]);
                        }
                        if step.noise > 0.0 {
                            fill_normals(key, i as u32 + 1, (lo + k) as u64, &mut z);
                        }
                        reverse_step(step, &x[row.clone()], &f[row.clone()], &[], mu, sigma, &z, &mut next);
                        x[row].copy_from_slice(&next);
                    }
                }
                sa.normalizer.denormalize_rows(&mut x);
                x
            })
            .collect();
        blocks.concat()
    };
    // Roughness: the rms step-to-step change of each interleaved channel (acceleration or speed,
    // yaw rate or heading), over all paths, as a ratio to the held-out futures' own.
    let rough = |x: &[f32], ch: usize| {
        let (mut s2, mut n) = (0f64, 0usize);
        for p in x.chunks_exact(d) {
            for j in (ch + 2..d).step_by(2) {
                s2 += ((p[j] - p[j - 2]) as f64).powi(2);
                n += 1;
            }
        }
        (s2 / n as f64).sqrt()
    };
    let (r0, r1) = (rough(&held.x, 0), rough(&held.x, 1));
    let score = |x: &[f32]| {
        let m = task.score(&Samples { x, requested: &requested, scenes: Some(&rows) }, held).unwrap();
        format!(
            "{:>8.1}% {:>9.1}% {:>7.3} {:>9.3} {:>9.3}",
            100.0 * m.extra["offroad_rate"],
            100.0 * m.extra["collision_rate"],
            m.accuracy,
            rough(x, 0) / r0,
            rough(x, 1) / r1
        )
    };
    let r = &reference.metrics;
    println!(
        "{} samples on {scenes} scenes; `dmc eval` of {}: off-road {:.1}%, collisions {:.1}%, ACC {:.3}",
        requested.len(),
        na.name,
        100.0 * r.extra["offroad_rate"],
        100.0 * r.extra["collision_rate"],
        r.accuracy
    );
    println!(
        "{:<6} {:<6} {:>8} {:>9} {:>10} {:>7} {:>9} {:>9}",
        "upper", "lower", "t_switch", "off-road", "collision", "ACC", "rough[0]", "rough[1]"
    );
    println!("{:<6} {:<6} {:>8} {}", "eval", "-", "-", score(&reference.samples));
    let switches: &[usize] = &[0, 10, 30, 100, 200, 400, 1000];
    for (upper, lower) in [(&na, &nb), (&nb, &na)] {
        for &t_switch in switches {
            let x = chain(upper, lower, t_switch);
            println!("{:<6} {:<6} {t_switch:>8} {}", upper.name, lower.name, score(&x));
        }
    }
}
