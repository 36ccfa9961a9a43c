//! The context tokens of a drive row (the layout is in the [`super`] module docs): the ego,
//! the agents, the `-routes` tasks' candidate routes and the nearest lane segments.

use super::geom::{self, Polyline, P2};
use super::scene::{self, Scene, VEHICLE_LENGTH, VEHICLE_WIDTH};
use super::{
    Context, F_HEADING, F_SIZE, F_SPEED, F_TYPE, LANE_POINTS, POS_SCALE, ROUTE_AHEAD, SEGMENT_LENGTH,
    SIZE_SCALE, SPEED_SCALE, TOKENS,
};

/// The context tokens `[M * C]` and mask `[M]` of a scene for the tasks without routes (module
/// docs give the layout).
pub fn tokens(scene: &Scene) -> (Vec<f32>, Vec<bool>) {
    tokens_with(scene, Context::Lanes)
}

/// Lane (or route) pieces of at most [`SEGMENT_LENGTH`], each as its distance to the ego, its
/// [`LANE_POINTS`] points and its length.
fn segments<'l>(lines: impl Iterator<Item = &'l Polyline>) -> Vec<(f64, Vec<P2>, f64)> {
    let mut segs = Vec::new();
    for lane in lines {
        let l = lane.length();
        let n = (l / SEGMENT_LENGTH).ceil().max(1.0) as usize;
        for k in 0..n {
            let pts = lane.resample(l * k as f64 / n as f64, l * (k + 1) as f64 / n as f64, LANE_POINTS);
            let d = pts.iter().map(|p| p[0].hypot(p[1])).fold(f64::INFINITY, f64::min);
            segs.push((d, pts, l / n as f64));
        }
    }
    segs
}

/// The context tokens `[M * C]` (C = `context.features()`) and mask `[M]` of a scene (module
/// docs give the layout).
pub fn tokens_with(scene: &Scene, context: Context) -> (Vec<f32>, Vec<bool>) {
    let c = context.features();
    let mut ctx = vec![0.0f32; TOKENS * c];
    let mut mask = vec![false; TOKENS];
    let mut put = |i: usize, pts: &[P2], heading: (f64, f64), speed: f64, size: (f64, f64), kind: usize| {
        let t = &mut ctx[i * c..(i + 1) * c];
        for (j, p) in pts.iter().enumerate().take(LANE_POINTS) {
            t[2 * j] = (p[0] / POS_SCALE) as f32;
            t[2 * j + 1] = (p[1] / POS_SCALE) as f32;
        }
        t[F_HEADING] = heading.0 as f32;
        t[F_HEADING + 1] = heading.1 as f32;
        t[F_SPEED] = (speed / SPEED_SCALE) as f32;
        t[F_SIZE] = (size.0 / SIZE_SCALE) as f32;
        t[F_SIZE + 1] = (size.1 / SIZE_SCALE) as f32;
        t[F_TYPE + kind] = 1.0;
        mask[i] = true;
    };
    put(0, &[[0.0, 0.0]], (1.0, 0.0), scene.v0, (VEHICLE_LENGTH, VEHICLE_WIDTH), 2);
    for (i, a) in scene.agents.iter().enumerate() {
        let (c, h) = a.states[0];
        put(1 + i, &[c], (h.cos(), h.sin()), a.speed, (a.length, a.width), 1);
    }
    let mut piece = |i: usize, pts: &[P2], len: f64, kind: usize| {
        let d = geom::sub(pts[LANE_POINTS - 1], pts[0]);
        let n = geom::norm(d).max(1e-9);
        put(i, pts, (d[0] / n, d[1] / n), 0.0, (len, scene::LANE_WIDTH), kind);
    };
    let mut first = 1 + scene.agents.len();
    if context == Context::Routes {
        // In route order, each from the ego on: at most 3 routes of 5 pieces.
        let segs = segments(scene.candidate_routes(ROUTE_AHEAD).iter());
        for (i, (_, pts, len)) in segs.iter().take(TOKENS - first).enumerate() {
            piece(first + i, pts, *len, 3);
        }
        first = (first + segs.len()).min(TOKENS);
    }
    let mut segs = segments(scene.lanes.iter());
    segs.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (i, (_, pts, len)) in segs.iter().take(TOKENS - first).enumerate() {
        piece(first + i, pts, *len, 0);
    }
    (ctx, mask)
}
