//! The figures of `dmc bench --from FILE --plot OUT.png`: a metric per network evaluation of a
//! sampler sweep, and one metric against another across methods.

use super::{method_name, metric_of, sampler_name, BenchLine};
use crate::sampler::Method;

/// A quality-per-cost figure of a sampler sweep (`dmc bench --from FILE --plot OUT.png`): metric
/// `metric` of every line against log10 of its forward rows per trajectory, one curve per
/// (method, sampler), the data's own value as a grey line when the lines carry it.
pub fn nfe_plot(lines: &[BenchLine], metric: &str, path: &std::path::Path) -> crate::Result<()> {
    use crate::task::plot::{mode_color, Figure, Mark, LIGHT_GREY};
    let mut curves: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    let one_method = lines.windows(2).all(|w| w[0].method == w[1].method);
    for l in lines {
        let (Some(y), nfe) = (metric_of(&l.metrics, metric), l.forward_per_trajectory()) else { continue };
        if !y.is_finite() || nfe <= 0.0 {
            continue;
        }
        let sampler = l.sampler.map_or(String::new(), sampler_name);
        let name = if one_method { sampler } else { format!("{} {sampler}", method_name(l.method)) };
        match curves.iter_mut().find(|(n, _)| *n == name) {
            Some((_, pts)) => pts.push((nfe.log10(), y)),
            None => curves.push((name, vec![(nfe.log10(), y)])),
        }
    }
    if curves.is_empty() {
        return Err(crate::Error::invalid(format!("--plot: no line has the metric `{metric}`")));
    }
    let reference =
        lines.iter().find_map(|l| l.metrics.reference.as_deref()).and_then(|r| metric_of(r, metric));
    let pts = curves.iter().flat_map(|(_, p)| p.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if let Some(r) = reference {
        (y0, y1) = (y0.min(r), y1.max(r));
    }
    let pad = 0.05 * (y1 - y0).max(1e-9);
    let mut f = Figure::new(1000, 600, (x0 - 0.05, x1 + 0.05), (y0 - pad, y1 + pad));
    f.reserve_legend(300);
    f.axes("log10 forward rows per trajectory", metric);
    let what =
        if one_method { format!("{} sampling: ", method_name(lines[0].method)) } else { String::new() };
    f.title(&format!("{what}{metric} per network evaluation"));
    let mut legend = Vec::new();
    if let Some(r) = reference {
        f.polyline(&[(x0 - 0.05, r), (x1 + 0.05, r)], LIGHT_GREY, 2.0);
        legend.push(("data (held-out)".to_string(), LIGHT_GREY, Mark::Line));
    }
    for (i, (name, pts)) in curves.iter_mut().enumerate() {
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        f.polyline(pts, mode_color(i), 2.5);
        let xy: Vec<f32> = pts.iter().flat_map(|&(x, y)| [x as f32, y as f32]).collect();
        f.scatter(&xy, mode_color(i), 4.0, 1.0);
        legend.push((name.trim().to_string(), mode_color(i), Mark::Line));
    }
    f.legend(&legend);
    f.save(path)
}

/// A trade-off figure of stored lines (`dmc bench --from FILE --plot OUT.png --plot-x X`): metric
/// `y` against metric `x`, one colour per method, each point labelled by its scale (cg, cfg) or
/// its model (lines of one method from several models, as in a prior ablation), points of a
/// scaled method joined in the order of their scale; the data's own point (the `data` row) in
/// grey when the lines carry both metrics for it. This is the figure behind "at matched
/// accuracy, which method leaves the road less".
pub fn tradeoff_plot(lines: &[BenchLine], x: &str, y: &str, path: &std::path::Path) -> crate::Result<()> {
    use crate::task::plot::{bounds_2d, mode_color, Figure, Mark};
    const DATA_GREY: [u8; 3] = [110, 110, 110];
    let by_model = |m: Method| {
        let mut names = lines.iter().filter(|l| l.method == m).map(|l| l.model.as_str());
        let first = names.next();
        names.any(|n| Some(n) != first)
    };
    /// One point: x, y, its label, its scale (NaN without one).
    type Point = (f64, f64, String, f64);
    let mut groups: Vec<(Method, Vec<Point>)> = Vec::new();
    for l in lines {
        let (Some(vx), Some(vy)) = (metric_of(&l.metrics, x), metric_of(&l.metrics, y)) else { continue };
        if !vx.is_finite() || !vy.is_finite() {
            continue;
        }
        let label = match l.scale {
            Some(s) => format!("{s}"),
            None if by_model(l.method) => l.model.clone(),
            None => String::new(),
        };
        let label = match &l.only_mode {
            Some(m) => format!("{label} {m}").trim().to_string(),
            None => label,
        };
        let p = (vx, vy, label, l.scale.unwrap_or(f64::NAN));
        match groups.iter_mut().find(|(m, _)| *m == l.method) {
            Some((_, pts)) => pts.push(p),
            None => groups.push((l.method, vec![p])),
        }
    }
    if groups.is_empty() {
        return Err(crate::Error::invalid(format!("--plot: no line has both `{x}` and `{y}`")));
    }
    let reference = lines.iter().find_map(|l| l.metrics.reference.as_deref()).and_then(|r| {
        let (vx, vy) = (metric_of(r, x)?, metric_of(r, y)?);
        (vx.is_finite() && vy.is_finite()).then_some((vx, vy))
    });
    let pts: Vec<f32> = groups
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| (q.0, q.1)))
        .chain(reference)
        .flat_map(|(px, py)| [px as f32, py as f32])
        .collect();
    let (xr, yr) = bounds_2d(&[&pts], 0.08);
    let mut f = Figure::new(1000, 650, xr, yr);
    f.reserve_legend(260);
    f.axes(x, y);
    f.title(&format!("{y} against {x}"));
    let mut legend = Vec::new();
    let label_at = |f: &mut Figure, vx: f64, vy: f64, s: &str, c| {
        let (px, py) = f.to_px(vx, vy);
        f.text(px.round() as i64 + 7, py.round() as i64 - 12, s, c, 1);
    };
    if let Some((rx, ry)) = reference {
        f.scatter(&[rx as f32, ry as f32], DATA_GREY, 6.0, 1.0);
        label_at(&mut f, rx, ry, "data", DATA_GREY);
        legend.push(("data (held-out)".to_string(), DATA_GREY, Mark::Dot));
    }
    for (i, (method, pts)) in groups.iter_mut().enumerate() {
        let c = mode_color(i);
        if pts.iter().all(|p| p.3.is_finite()) && pts.len() > 1 {
            pts.sort_by(|a, b| a.3.total_cmp(&b.3));
            let line: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, p.1)).collect();
            f.polyline(&line, c, 2.0);
        }
        for (vx, vy, label, _) in pts.iter() {
            f.scatter(&[*vx as f32, *vy as f32], c, 5.0, 1.0);
            label_at(&mut f, *vx, *vy, label, c);
        }
        legend.push((method_name(*method), c, Mark::Dot));
    }
    f.legend(&legend);
    f.save(path)
}
