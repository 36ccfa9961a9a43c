//! Where do drive samples collide? `cargo run --release --example drive_collisions -- COUPLED
//! UNIMODAL [SCENES] [ETA] [HELD_OUT_SEED]` evaluates a coupled `drive-states` model and
//! classifier guidance (eta, default 100) on a unimodal one over the same held-out scenes (100
//! DDPM steps, 6 per mode; the held-out set of `dmc eval`, or that of `--held-out-seed`), then
//! splits every sample's collision by what was asked and what came out:
//!
//! * pooled over samples, not averaged over modes (a mode with few on-road paths then weighs
//!   as little as it has paths);
//! * the requested mode equal to the scene's reference label (whose agents the scene generator
//!   cleared from the reference path) or not (agents were never cleared from it);
//! * the sample labelled as requested or not;
//! * the colliding agent standing, driving the ego's way, oncoming or crossing;
//! * the mean speed of the colliding and clean on-label samples of a mode at 2, 4, 6, 8 s.
mod common;

use common::{drive_samples, eval_model, rate};
use dmc::sampler::Method;
use dmc::task::drive::dynamics::rollout;
use dmc::task::drive::geom::{box_corners, boxes_overlap};
use dmc::task::drive::scene::{VEHICLE_LENGTH, VEHICLE_WIDTH};
use dmc::task::task_by_name;

struct Row {
    requested: u32,
    reference: u32,
    label: u32,
    collision: bool,
    offroad: bool,
    /// Kind of the first agent hit: 0 standing, 1 same way, 2 oncoming, 3 crossing.
    hit: Option<usize>,
    speeds: [f64; 4],
}

fn rows(r: &dmc::eval::EvalReport) -> Vec<Row> {
    drive_samples(r, true)
        .into_iter()
        .map(|s| {
            let (scene, o) = (&s.scene, &s.outcome);
            let states = rollout(&s.controls, scene.v0);
            let hit = states.iter().enumerate().skip(1).find_map(|(t, st)| {
                let ego = box_corners(st.p, st.theta, VEHICLE_LENGTH, VEHICLE_WIDTH);
                scene.agents.iter().find(|a| boxes_overlap(&ego, &a.corners(t))).map(|a| {
                    let h = a.states[0].1;
                    if a.speed == 0.0 {
                        0
                    } else if h.cos() > 0.7 {
                        1
                    } else if h.cos() < -0.7 {
                        2
                    } else {
                        3
                    }
                })
            });
            Row {
                requested: s.requested,
                reference: s.reference,
                label: o.label,
                collision: o.collision,
                offroad: o.offroad,
                hit,
                speeds: [20, 40, 60, 80].map(|t| states[t].v),
            }
        })
        .collect()
}

fn report(name: &str, all: &[Row], names: &[String]) {
    println!("\n== {name}: {} samples", all.len());
    let pick = |f: &dyn Fn(&Row) -> bool| all.iter().filter(|r| f(r)).collect::<Vec<&Row>>();
    let sets: [(&str, Vec<&Row>); 7] = [
        ("all", pick(&|_| true)),
        ("on the road", pick(&|r| !r.offroad)),
        ("asked = reference", pick(&|r| r.requested == r.reference)),
        ("asked != reference", pick(&|r| r.requested != r.reference)),
        ("on label", pick(&|r| r.label == r.requested)),
        ("off label", pick(&|r| r.label != r.requested)),
        (
            "!= ref, on label, on road",
            pick(&|r| r.requested != r.reference && r.label == r.requested && !r.offroad),
        ),
    ];
    println!("{:<28} {:>14} {:>14}", "samples", "collision", "off-road");
    for (n, s) in &sets {
        println!("{n:<28} {} {}", rate(s, |r| r.collision), rate(s, |r| r.offroad));
    }
    let hits = pick(&|r| r.collision);
    let kinds = ["standing", "same way", "oncoming", "crossing"];
    let counts: Vec<String> = (0..4)
        .map(|k| format!("{} {}", kinds[k], hits.iter().filter(|r| r.hit == Some(k)).count()))
        .collect();
    println!("first agent hit: {}", counts.join(", "));
    println!(
        "{:<20} {:>5} {:>14} {:>14}  mean speed at 2/4/6/8 s: hit | clean",
        "asked", "n", "collision", "!=ref coll"
    );
    for m in 0..names.len() as u32 {
        let s = pick(&|r| r.requested == m);
        let off = pick(&|r| r.requested == m && r.reference != m);
        let mean = |f: &dyn Fn(&Row) -> bool| {
            let v: Vec<&&Row> = s.iter().filter(|r| r.label == m && f(r)).collect();
            let n = v.len().max(1) as f64;
            let m: Vec<String> =
                (0..4).map(|i| format!("{:4.1}", v.iter().map(|r| r.speeds[i]).sum::<f64>() / n)).collect();
            format!("{} ({:>2})", m.join(" "), v.len())
        };
        println!(
            "{:<20} {:>5} {} {}  {} | {}",
            names[m as usize],
            s.len(),
            rate(&s, |r| r.collision),
            rate(&off, |r| r.collision),
            mean(&|r| r.collision),
            mean(&|r| !r.collision)
        );
    }
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (coupled, unimodal) = (&a[1], &a[2]);
    let scenes: usize = a.get(3).map_or(32, |s| s.parse().unwrap());
    let eta: f64 = a.get(4).map_or(100.0, |s| s.parse().unwrap());
    let seed: Option<u64> = a.get(5).map(|s| s.parse().unwrap());
    let task = task_by_name("drive-states").unwrap();
    let names = task.label_names();
    let coupled = eval_model(coupled, Method::Coupled, 1.0, scenes, seed, task.as_ref());
    report("coupled", &rows(&coupled), &names);
    let cg = eval_model(unimodal, Method::Cg, eta, scenes, seed, task.as_ref());
    report(&format!("cg eta {eta}"), &rows(&cg), &names);
}
