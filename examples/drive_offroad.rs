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
mod common;

use std::collections::HashMap;

use common::{drive_samples, eval_model, rate};
use dmc::sampler::Method;
use dmc::task::task_by_name;

struct Row {
    requested: u32,
    reachable: bool,
    offroad: bool,
    on_label: bool,
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (model, task_name) = (&a[1], &a[2]);
    let scenes: usize = a.get(3).map_or(32, |s| s.parse().unwrap());
    let held_out_seed: Option<u64> = a.get(4).map(|s| s.parse().unwrap());
    let tries: usize = a.get(5).map_or(512, |s| s.parse().unwrap());
    let task = task_by_name(task_name).unwrap();
    let r = eval_model(model, Method::Coupled, 1.0, scenes, held_out_seed, task.as_ref());
    let mut reach: HashMap<(usize, u32), bool> = HashMap::new();
    let rows: Vec<Row> = drive_samples(&r, task_name.starts_with("drive-states"))
        .into_iter()
        .map(|s| {
            let reachable = *reach.entry((s.row, s.requested)).or_insert_with(|| {
                let seed = (s.row as u64) << 8 | u64::from(s.requested);
                !s.scene.blind_futures(s.requested, 1, tries, seed).is_empty()
            });
            Row {
                requested: s.requested,
                reachable,
                offroad: s.outcome.offroad,
                on_label: s.outcome.label == s.requested,
            }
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
