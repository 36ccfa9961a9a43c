//! The figures of `dmc bench --from FILE --plot OUT.png`: a metric per network evaluation of a
//! sampler sweep, and one metric against another across methods. Each point is one
//! configuration (its lines over training and sampling seeds): the mean, with its 95% interval
//! as an error bar where there are seeds to give one. Drawn with `plotters` on an RGB buffer in
//! DejaVu Sans (embedded), encoded as PNG like the task figures.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::seeds::{configurations, seed_stat};
use super::{method_name, metric_of, sampler_name, BenchLine};
use crate::error::{Error, Result};
use crate::sampler::Method;
use crate::task::plot::{mode_color, Rgb};

/// DejaVu Sans (its licence beside it in `assets/fonts/`).
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";
const DATA_GREY: RGBColor = RGBColor(120, 120, 120);

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // the embedded file is a valid font: a failure here is a build defect
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .unwrap_or_else(|_| panic!("the embedded DejaVu Sans does not parse"));
    });
}

fn rgb(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn plot_err(path: &std::path::Path, e: impl std::fmt::Display) -> Error {
    Error::io(path, std::io::Error::other(e.to_string()))
}

/// One configuration's point: its mean and 95% half-width (0 without seeds to give one).
#[derive(Clone, Debug, PartialEq)]
pub struct Point {
    /// x and its half-width.
    pub x: (f64, f64),
    /// y and its half-width.
    pub y: (f64, f64),
    /// A point's label (its scale or model; empty for none).
    pub label: String,
    /// The scale of a guidance sweep (NaN without one): the order its points are joined in.
    pub scale: f64,
}

/// A configuration's `metric` as (mean, half-width), `None` when no line has it or it is not
/// finite.
fn stat(group: &[&BenchLine], metric: &str) -> Option<(f64, f64)> {
    let s = seed_stat(group, |l| metric_of(&l.metrics, metric))?;
    s.mean.is_finite().then(|| (s.mean, s.half_width.filter(|h| h.is_finite()).unwrap_or(0.0)))
}

/// Draw `f` onto a `w x h` RGB canvas and write it to `path` as PNG (through a temporary name).
fn render(
    path: &std::path::Path,
    (w, h): (u32, u32),
    f: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> std::result::Result<(), String>,
) -> Result<()> {
    register_font();
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
        f(&root).map_err(|e| plot_err(path, e))?;
        root.present().map_err(|e| plot_err(path, e))?;
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().map_err(|e| plot_err(path, e))?;
        wr.write_image_data(&buf).map_err(|e| plot_err(path, e))?;
    }
    crate::output::write_file_atomic(path, &out)
}

/// `[lo, hi]` of `v` padded by `pad` of its span (a span of 0 padded by 1% of the value, or 1).
fn range(v: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (lo, hi) = v.fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x), b.max(x)));
    let span = hi - lo;
    let p = if span > 0.0 { pad * span } else { (0.01 * lo.abs()).max(1e-3) };
    (lo - p, hi + p)
}

/// A quality-per-cost figure of a sampler sweep (`dmc bench --from FILE --plot OUT.png`): metric
/// `metric` of every configuration against log10 of its forward rows per trajectory, one curve
/// per (method, sampler), error bars of the 95% interval over seeds, and the data's own value
/// as a grey line when the lines carry it.
pub fn nfe_plot(lines: &[BenchLine], metric: &str, path: &std::path::Path) -> Result<()> {
    let one_method = lines.windows(2).all(|w| w[0].method == w[1].method);
    let mut curves: Vec<(String, Vec<Point>)> = Vec::new();
    for g in configurations(lines) {
        let (Some(y), nfe) = (stat(&g, metric), g[0].forward_per_trajectory()) else { continue };
        if nfe <= 0.0 {
            continue;
        }
        let sampler = g[0].sampler.map_or(String::new(), sampler_name);
        let name = if one_method { sampler } else { format!("{} {sampler}", method_name(g[0].method)) };
        let p = Point { x: (nfe.log10(), 0.0), y, label: String::new(), scale: f64::NAN };
        match curves.iter_mut().find(|(n, _)| *n == name) {
            Some((_, pts)) => pts.push(p),
            None => curves.push((name.trim().to_string(), vec![p])),
        }
    }
    if curves.is_empty() {
        return Err(Error::invalid(format!("--plot: no line has the metric `{metric}`")));
    }
    let reference =
        lines.iter().find_map(|l| l.metrics.reference.as_deref()).and_then(|r| metric_of(r, metric));
    let all = || curves.iter().flat_map(|(_, p)| p.iter());
    let xr = range(all().map(|p| p.x.0), 0.05);
    let yr = range(all().flat_map(|p| [p.y.0 - p.y.1, p.y.0 + p.y.1]).chain(reference), 0.08);
    let what =
        if one_method { format!("{} sampling: ", method_name(lines[0].method)) } else { String::new() };
    let title = format!("{what}{metric} per network evaluation");
    render(path, (1000, 620), |root| {
        let e = |e: DrawingAreaErrorKind<_>| e.to_string();
        let mut chart = ChartBuilder::on(root)
            .caption(&title, (FAMILY, 24))
            .margin(16)
            .x_label_area_size(52)
            .y_label_area_size(72)
            .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("log10 forward rows per trajectory")
            .y_desc(metric)
            .label_style((FAMILY, 15))
            .axis_desc_style((FAMILY, 17))
            .light_line_style(RGBColor(238, 238, 238))
            .draw()
            .map_err(e)?;
        if let Some(r) = reference {
            chart
                .draw_series(LineSeries::new([(xr.0, r), (xr.1, r)], DATA_GREY.stroke_width(2)))
                .map_err(e)?
                .label("data (held-out)")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 22, y)], DATA_GREY.stroke_width(2)));
        }
        for (i, (name, pts)) in curves.iter_mut().enumerate() {
            let c = rgb(mode_color(i));
            pts.sort_by(|a, b| a.x.0.total_cmp(&b.x.0));
            draw_error_bars(&mut chart, pts, c.stroke_width(2))?;
            chart
                .draw_series(LineSeries::new(pts.iter().map(|p| (p.x.0, p.y.0)), c.stroke_width(2)))
                .map_err(e)?
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 22, y)], c.stroke_width(3)));
            chart.draw_series(pts.iter().map(|p| Circle::new((p.x.0, p.y.0), 4, c.filled()))).map_err(e)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((FAMILY, 15))
            .background_style(WHITE.mix(0.9))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .map_err(e)
    })
}

/// Draw the vertical (and, where x has one, horizontal) 95% error bars of `pts`.
fn draw_error_bars<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    pts: &[Point],
    style: ShapeStyle,
) -> std::result::Result<(), String> {
    let v = pts.iter().filter(|p| p.y.1 > 0.0);
    chart
        .draw_series(v.map(|p| ErrorBar::new_vertical(p.x.0, p.y.0 - p.y.1, p.y.0, p.y.0 + p.y.1, style, 8)))
        .map_err(|e| e.to_string())?;
    let h = pts.iter().filter(|p| p.x.1 > 0.0);
    chart
        .draw_series(
            h.map(|p| ErrorBar::new_horizontal(p.y.0, p.x.0 - p.x.1, p.x.0, p.x.0 + p.x.1, style, 8)),
        )
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// Where each label goes: beside its point at the first of eight offsets whose box overlaps
/// no label placed before it and no other point's marker (boxes in pixels: left, top, right,
/// bottom), else at the first offset. `size` is a label's width and height.
pub fn place_labels(points: &[(i32, i32)], sizes: &[(i32, i32)]) -> Vec<(i32, i32)> {
    const GAP: i32 = 7;
    const MARK: i32 = 6;
    let overlaps =
        |a: (i32, i32, i32, i32), b: (i32, i32, i32, i32)| a.0 < b.2 && b.0 < a.2 && a.1 < b.3 && b.1 < a.3;
    let mut placed: Vec<(i32, i32, i32, i32)> = Vec::new();
    let mut out = Vec::new();
    for (i, (&(px, py), &(w, h))) in points.iter().zip(sizes).enumerate() {
        let offsets = [
            (GAP, -h - 2),
            (GAP, 2),
            (-w - GAP, -h - 2),
            (-w - GAP, 2),
            (-w / 2, -h - GAP - 2),
            (-w / 2, GAP + 2),
            (GAP, -h / 2),
            (-w - GAP, -h / 2),
        ];
        let free = |&(dx, dy): &(i32, i32)| {
            let r = (px + dx, py + dy, px + dx + w, py + dy + h);
            placed.iter().all(|&q| !overlaps(r, q))
                && points.iter().enumerate().all(|(j, &(qx, qy))| {
                    j == i || !overlaps(r, (qx - MARK, qy - MARK, qx + MARK, qy + MARK))
                })
        };
        let (dx, dy) = offsets.iter().copied().find(free).unwrap_or(offsets[0]);
        placed.push((px + dx, py + dy, px + dx + w, py + dy + h));
        out.push((px + dx, py + dy));
    }
    out
}

/// A trade-off figure of stored lines (`dmc bench --from FILE --plot OUT.png --plot-x X`): metric
/// `y` against metric `x`, one colour and marker per method, each configuration's mean with its
/// 95% intervals on both axes, labelled by its scale (cg, cfg) or its model (lines of one method
/// from several models, as in a prior ablation), points of a scaled method joined in the order
/// of their scale; labels placed so that none covers another or a point; the data's own point
/// (the `data` row) in grey when the lines carry both metrics for it. This is the figure behind
/// "at matched accuracy, which method leaves the road less".
pub fn tradeoff_plot(lines: &[BenchLine], x: &str, y: &str, path: &std::path::Path) -> Result<()> {
    let by_model = |m: Method| {
        let mut names = lines.iter().filter(|l| l.method == m).map(|l| l.model.as_str());
        let first = names.next();
        names.any(|n| Some(n) != first)
    };
    let mut groups: Vec<(Method, Vec<Point>)> = Vec::new();
    for g in configurations(lines) {
        let (Some(px), Some(py)) = (stat(&g, x), stat(&g, y)) else { continue };
        let l = g[0];
        let label = match l.scale {
            Some(s) => format!("{s}"),
            None if by_model(l.method) => l.model.clone(),
            None => String::new(),
        };
        let label = match &l.only_mode {
            Some(m) => format!("{label} {m}").trim().to_string(),
            None => label,
        };
        let p = Point { x: px, y: py, label, scale: l.scale.unwrap_or(f64::NAN) };
        match groups.iter_mut().find(|(m, _)| *m == l.method) {
            Some((_, pts)) => pts.push(p),
            None => groups.push((l.method, vec![p])),
        }
    }
    if groups.is_empty() {
        return Err(Error::invalid(format!("--plot: no line has both `{x}` and `{y}`")));
    }
    let reference = lines.iter().find_map(|l| l.metrics.reference.as_deref()).and_then(|r| {
        let (vx, vy) = (metric_of(r, x)?, metric_of(r, y)?);
        (vx.is_finite() && vy.is_finite()).then_some((vx, vy))
    });
    let all = || groups.iter().flat_map(|(_, p)| p.iter());
    let xr = range(all().flat_map(|p| [p.x.0 - p.x.1, p.x.0 + p.x.1]).chain(reference.map(|r| r.0)), 0.1);
    let yr = range(all().flat_map(|p| [p.y.0 - p.y.1, p.y.0 + p.y.1]).chain(reference.map(|r| r.1)), 0.1);
    let title = format!("{y} against {x}");
    render(path, (1100, 700), |root| {
        let e = |e: DrawingAreaErrorKind<_>| e.to_string();
        let mut chart = ChartBuilder::on(root)
            .caption(&title, (FAMILY, 24))
            .margin(16)
            .x_label_area_size(52)
            .y_label_area_size(72)
            .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc(x)
            .y_desc(y)
            .label_style((FAMILY, 15))
            .axis_desc_style((FAMILY, 17))
            .light_line_style(RGBColor(238, 238, 238))
            .draw()
            .map_err(e)?;
        // every marker and its label, in pixels, to place the labels clear of each other
        let mut marks: Vec<((f64, f64), String, RGBColor)> = Vec::new();
        if let Some((rx, ry)) = reference {
            chart
                .draw_series([Circle::new((rx, ry), 6, DATA_GREY.filled())])
                .map_err(e)?
                .label("data (held-out)")
                .legend(|(x, y)| Circle::new((x + 10, y), 5, DATA_GREY.filled()));
            marks.push(((rx, ry), "data".into(), DATA_GREY));
        }
        for (i, (method, pts)) in groups.iter_mut().enumerate() {
            let c = rgb(mode_color(i));
            if pts.iter().all(|p| p.scale.is_finite()) && pts.len() > 1 {
                pts.sort_by(|a, b| a.scale.total_cmp(&b.scale));
                chart
                    .draw_series(LineSeries::new(pts.iter().map(|p| (p.x.0, p.y.0)), c.stroke_width(2)))
                    .map_err(e)?;
            }
            draw_error_bars(&mut chart, pts, c.mix(0.6).stroke_width(2))?;
            // hollow markers of a shape per method, so that a method under another shows
            let size = 7 + 2 * (groups_len_hint(i) as i32);
            let series = match i % 3 {
                0 => chart.draw_series(pts.iter().map(|p| {
                    EmptyElement::at((p.x.0, p.y.0)) + Circle::new((0, 0), size, c.stroke_width(2))
                })),
                1 => chart.draw_series(pts.iter().map(|p| {
                    EmptyElement::at((p.x.0, p.y.0))
                        + Rectangle::new([(-size, -size), (size, size)], c.stroke_width(2))
                })),
                _ => chart.draw_series(pts.iter().map(|p| {
                    EmptyElement::at((p.x.0, p.y.0))
                        + Polygon::new(vec![(0, -size - 2), (size + 2, size), (-size - 2, size)], c.mix(0.25))
                        + PathElement::new(
                            vec![(0, -size - 2), (size + 2, size), (-size - 2, size), (0, -size - 2)],
                            c.stroke_width(2),
                        )
                })),
            }
            .map_err(e)?;
            series
                .label(method_name(*method))
                .legend(move |(x, y)| Circle::new((x + 10, y), 6, c.stroke_width(2)));
            for p in pts.iter() {
                marks.push(((p.x.0, p.y.0), p.label.clone(), c));
            }
        }
        let font = (FAMILY, 14).into_font();
        let px: Vec<(i32, i32)> = marks.iter().map(|(xy, _, _)| chart.backend_coord(xy)).collect();
        let sizes: Vec<(i32, i32)> = marks
            .iter()
            .map(|(_, s, _)| {
                let (w, h) = root
                    .estimate_text_size(s, &TextStyle::from(font.clone()))
                    .unwrap_or((8 * s.len() as u32, 14));
                (w as i32, h as i32)
            })
            .collect();
        for ((&(lx, ly), (_, s, c)), _) in place_labels(&px, &sizes).iter().zip(&marks).zip(&px) {
            if !s.is_empty() {
                root.draw(&Text::new(s.clone(), (lx, ly), font.clone().color(c))).map_err(e)?;
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font((FAMILY, 15))
            .background_style(WHITE.mix(0.9))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .map_err(e)
    })
}

/// The marker size step of method `i`: later methods draw larger hollow markers, so a point of
/// an earlier method sits visibly inside one of a later method at the same place.
fn groups_len_hint(i: usize) -> usize {
    i.min(3)
}

#[cfg(test)]
mod tests {
    use super::place_labels;

    fn boxes(points: &[(i32, i32)], sizes: &[(i32, i32)]) -> Vec<(i32, i32, i32, i32)> {
        place_labels(points, sizes).iter().zip(sizes).map(|(&(x, y), &(w, h))| (x, y, x + w, y + h)).collect()
    }

    fn overlap(a: (i32, i32, i32, i32), b: (i32, i32, i32, i32)) -> bool {
        a.0 < b.2 && b.0 < a.2 && a.1 < b.3 && b.1 < a.3
    }

    /// Labels of points that crowd (four at one place, as CFG's and the conditional model's
    /// points do) are placed so that none covers another or another point's marker.
    #[test]
    fn crowded_labels_cover_neither_each_other_nor_the_points() {
        let points = [(100, 100), (100, 100), (103, 98), (100, 104), (300, 300)];
        let sizes = [(30, 14), (24, 14), (40, 14), (18, 14), (30, 14)];
        let b = boxes(&points, &sizes);
        for i in 0..b.len() {
            for j in 0..b.len() {
                assert!(i == j || !overlap(b[i], b[j]), "labels {i} and {j} overlap: {b:?}");
            }
            for (j, &(x, y)) in points.iter().enumerate() {
                if (x, y) != points[i] {
                    assert!(
                        !overlap(b[i], (x - 6, y - 6, x + 6, y + 6)),
                        "label {i} covers point {j}: {b:?}"
                    );
                }
            }
        }
        // a lone point's label sits up and to the right of it
        assert_eq!(place_labels(&[(50, 50)], &[(20, 10)]), [(57, 38)]);
    }
}
