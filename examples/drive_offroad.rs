//! Which requests can stay on the road? `cargo run --release --example drive_offroad -- MODEL
//! TASK [SCENES] [HELD_OUT_SEED] [TRIES]` evaluates a coupled drive model (task `drive`,
//! `drive-states` or their `-routes` forms; 100 DDPM steps, 6 per mode, the held-out set of
//! `dmc eval` or that of `--held-out-seed`) and splits its off-road rate by whether the scene
//! generator's own driver can reach the requested mode on the road from that start: a
//! (scene, mode) pair is *reachable* when [`Scene::blind_futures`] finds one future of that
//! label that stays on the road in TRIES tries (default 512: each try draws a route and a speed
//! goal as the generator does).
//!
//! The data only holds futures that stay on the road, so a model of it has no on-road future to
//! give for an unreachable request: the evaluation's feasible modes are a heuristic of the
//! layout and the start speed, and a request it admits may still be one the road does not.
//!
//! [`Scene::blind_futures`]: dmc::task::drive::scene::Scene::blind_futures
use std::collections::HashMap;

use dmc::eval::{evaluate, EvalOptions};
use dmc::model::ModelFile;
use dmc::nn::Denoiser;
use dmc::sampler::{CpuBackend, Method};
use dmc::task::drive::dynamics::controls_of_states;
use dmc::task::drive::{outcome, scene_of};
use dmc::task::task_by_name;

struct Row {
    requested: u32,
    reachable: bool,
    offroad: bool,
    on_label: bool,
}

fn rate(rows: &[&Row], f: impl Fn(&Row) -> bool) -> String {
    let n = rows.len();
    if n == 0 {
        return format!("{:>14}", "-");
    }
    let k = rows.iter().filter(|r| f(r)).count();
    format!("{:>6.1}% ({:>4})", 100.0 * k as f64 / n as f64, n)
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (model, task_name) = (&a[1], &a[2]);
    let scenes: usize = a.get(3).map_or(32, |s| s.parse().unwrap());
    let held_out_seed: Option<u64> = a.get(4).map(|s| s.parse().unwrap());
    let tries: usize = a.get(5).map_or(512, |s| s.parse().unwrap());
    let task = task_by_name(task_name).unwrap();
    let states = task_name.starts_with("drive-states");
    let m = ModelFile::load(model).unwrap().model;
    let net = Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap();
    let mut backend = CpuBackend::new(net, None).unwrap();
    let o = EvalOptions {
        method: Method::Coupled,
        steps: Some(100),
        per_mode: 6,
        scenes,
        reference: false,
        ..EvalOptions::default()
    };
    let o = EvalOptions { held_out_seed: held_out_seed.unwrap_or(o.held_out_seed), ..o };
    let r = evaluate(&m, task.as_ref(), &mut backend, &o).unwrap();
    let (held, d) = (&r.held_out, r.held_out.dim);
    let scene_rows = r.scene_rows.as_ref().unwrap();
    let mut reach: HashMap<(usize, u32), bool> = HashMap::new();
    let rows: Vec<Row> = r
        .samples
        .chunks_exact(d)
        .zip(&r.requested)
        .zip(scene_rows)
        .map(|((x, &requested), &row)| {
            let ctx = held.row_context(row);
            let v0 = ctx.extra("v0").unwrap()[0] as f64;
            let scene = scene_of(held, row).unwrap();
            let reachable = *reach.entry((row, requested)).or_insert_with(|| {
                !scene.blind_futures(requested, 1, tries, (row as u64) << 8 | u64::from(requested)).is_empty()
            });
            let u: Vec<f32> = if states {
                controls_of_states(x, v0).iter().map(|&v| v as f32).collect()
            } else {
                x.to_vec()
            };
            let o = outcome(&u, v0, &scene, ctx.extra("ref_xy").unwrap());
            Row { requested, reachable, offroad: o.offroad, on_label: o.label == requested }
        })
        .collect();
    let pick = |f: &dyn Fn(&Row) -> bool| rows.iter().filter(|r| f(r)).collect::<Vec<&Row>>();
    let pairs = reach.len();
    let unreachable = reach.values().filter(|&&v| !v).count();
    println!(
        "{model}: {} samples, {pairs} (scene, mode) requests, {unreachable} of them unreachable on the road by the generator's driver in {tries} tries",
        rows.len()
    );
    println!("{:<22} {:>14} {:>14} {:>14}", "samples", "share", "off-road", "on label");
    let all = pick(&|_| true);
    for (name, f) in [
        ("all", &(|_: &Row| true) as &dyn Fn(&Row) -> bool),
        ("reachable", &|r: &Row| r.reachable),
        ("unreachable", &|r: &Row| !r.reachable),
    ] {
        let s = pick(f);
        println!("{name:<22} {} {} {}", rate(&all, f), rate(&s, |r| r.offroad), rate(&s, |r| r.on_label));
    }
    println!(
        "{:<22} {:>14} {:>22} {:>22}",
        "asked", "unreachable", "off-road (reachable)", "off-road (unreachable)"
    );
    for (mode, name) in task.label_names().iter().enumerate() {
        let s = pick(&|r| r.requested == mode as u32);
        let (ok, bad) = (
            pick(&|r| r.requested == mode as u32 && r.reachable),
            pick(&|r| r.requested == mode as u32 && !r.reachable),
        );
        println!(
            "{name:<22} {} {:>22} {:>22}",
            rate(&s, |r| !r.reachable),
            rate(&ok, |r| r.offroad),
            rate(&bad, |r| r.offroad)
        );
    }
}
