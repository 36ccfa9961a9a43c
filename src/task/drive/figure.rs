//! The plot of one drive scene ([`Task::plot`](crate::task::Task::plot)).

use std::path::Path;

use super::dynamics::{rollout, DIM, MODE_NAMES};
use super::geom::{self, box_corners};
use super::scene::{self, VEHICLE_LENGTH, VEHICLE_WIDTH};
use super::{scene_of, Drive, MODES};
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::task::plot::{mode_color, Figure, Mark, LIGHT_GREY};
use crate::task::Samples;

impl Drive {
    /// The plot of [`Task::plot`](crate::task::Task::plot): one scene of `data` with the paths of
    /// `samples` in it.
    pub(super) fn plot_scene(&self, path: &Path, data: &Dataset, samples: &Samples<'_>) -> Result<()> {
        samples.check(DIM, MODES, data.len())?;
        Self::check_data(data)?;
        if data.is_empty() {
            return Err(Error::invalid("drive plot needs at least one scene"));
        }
        let row = samples.scenes.and_then(|s| s.first().copied()).unwrap_or(0);
        let scene = scene_of(data, row)?;
        let ctx = data.row_context(row);
        let v0 = ctx.extra("v0").expect("checked")[0] as f64;
        let reference = ctx.extra("ref_xy").expect("checked");
        let mut paths: Vec<(u32, Vec<(f64, f64)>)> = Vec::new();
        for (i, x) in samples.x.chunks_exact(DIM).enumerate() {
            if samples.scenes.is_none_or(|s| s[i] == row) {
                let x = self.controls(x, v0);
                paths
                    .push((samples.requested[i], rollout(&x, v0).iter().map(|s| (s.p[0], s.p[1])).collect()));
            }
        }
        let mut pts: Vec<(f64, f64)> =
            reference.chunks_exact(2).map(|p| (p[0] as f64, p[1] as f64)).collect();
        pts.push((0.0, 0.0));
        pts.extend(
            paths
                .iter()
                .flat_map(|(_, p)| p.iter().copied())
                .filter(|p| p.0.abs() < 400.0 && p.1.abs() < 400.0),
        );
        // Agents near the ego, so that the view shows what the ego might hit.
        pts.extend(
            scene
                .agents
                .iter()
                .map(|a| (a.states[0].0[0], a.states[0].0[1]))
                .filter(|p| p.0.hypot(p.1) < scene::NEAR),
        );
        let (lo, hi) = geom::bounds(&pts.iter().map(|p| [p.0, p.1]).collect::<Vec<_>>());
        let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
        let half = ((hi[0] - lo[0]).max(hi[1] - lo[1]) / 2.0 + 15.0).max(30.0);
        let mut f = Figure::new(1300, 900, (c[0] - half, c[0] + half), (c[1] - half, c[1] + half));
        f.reserve_legend(420);
        f.axes("x (m)", "y (m)");
        let road_grey = [150, 150, 150];
        for poly in &scene.area.polys {
            let mut p: Vec<(f64, f64)> = poly.iter().map(|q| (q[0], q[1])).collect();
            p.push(p[0]);
            f.polyline(&p, road_grey, 1.0);
        }
        for lane in &scene.lanes {
            f.polyline(&lane.pts.iter().map(|q| (q[0], q[1])).collect::<Vec<_>>(), LIGHT_GREY, 1.0);
        }
        for a in &scene.agents {
            let fut: Vec<(f64, f64)> = a.states.iter().map(|(q, _)| (q[0], q[1])).collect();
            f.polyline(&fut, [90, 90, 90], 1.0);
            let mut b: Vec<(f64, f64)> = a.corners(0).iter().map(|q| (q[0], q[1])).collect();
            b.push(b[0]);
            f.polyline(&b, [0, 0, 0], 2.0);
        }
        let mut legend = vec![
            ("road edge".to_string(), road_grey, Mark::Line),
            ("lanes".to_string(), LIGHT_GREY, Mark::Line),
            (format!("agents ({})", scene.agents.len()), [0, 0, 0], Mark::Line),
        ];
        for l in 0..MODES as u32 {
            let mine: Vec<&Vec<(f64, f64)>> = paths.iter().filter(|(m, _)| *m == l).map(|(_, p)| p).collect();
            for p in &mine {
                f.polyline(p, mode_color(l as usize), 1.5);
            }
            if !mine.is_empty() {
                legend.push((
                    format!("{} ({})", MODE_NAMES[l as usize], mine.len()),
                    mode_color(l as usize),
                    Mark::Line,
                ));
            }
        }
        let r: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
            .chain(reference.chunks_exact(2).map(|p| (p[0] as f64, p[1] as f64)))
            .collect();
        f.polyline(&r, [0, 0, 0], 3.0);
        legend.push(("reference".to_string(), [0, 0, 0], Mark::Line));
        let mut ego: Vec<(f64, f64)> = box_corners([0.0, 0.0], 0.0, VEHICLE_LENGTH, VEHICLE_WIDTH)
            .iter()
            .map(|q| (q[0], q[1]))
            .collect();
        ego.push(ego[0]);
        f.polyline(&ego, [214, 39, 40], 2.0);
        f.legend(&legend);
        let name = MODE_NAMES[data.labels[row] as usize];
        f.title(&format!("drive scene {row}: {:?}, v0 {v0:.1} m/s, ref. {name}", scene.layout));
        f.save(path)
    }
}
