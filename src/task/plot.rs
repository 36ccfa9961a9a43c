//! A small raster plotter for task figures (docs/tasks.md): scatter points and polylines in data
//! coordinates, a frame with ticks and tick labels, axis labels, a title and a legend, written
//! as a PNG. Text uses the public-domain 8x8 bitmap font of `font8x8`, so no system font is
//! needed.

use std::path::Path;

use crate::error::{Error, Result};

/// An RGB colour.
pub type Rgb = [u8; 3];

/// Colours of modes 0, 1, ... (matplotlib's tab10).
pub const PALETTE: [Rgb; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];
/// Held-out data in the background.
pub const LIGHT_GREY: Rgb = [200, 200, 200];
const BLACK: Rgb = [0, 0, 0];
const WHITE: Rgb = [255, 255, 255];
const GRID: Rgb = [238, 238, 238];

/// The colour of mode `i`.
pub fn mode_color(i: usize) -> Rgb {
    PALETTE[i % PALETTE.len()]
}

/// A figure: an RGB canvas with one plot area mapped to a data range.
pub struct Figure {
    width: usize,
    height: usize,
    pixels: Vec<Rgb>,
    /// Plot area in pixels: left, top, right, bottom.
    area: (usize, usize, usize, usize),
    x_range: (f64, f64),
    y_range: (f64, f64),
    legend_margin: usize,
}

/// A legend entry's marker.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mark {
    /// A filled disc (scatter points).
    Dot,
    /// A short line (curves, region outlines).
    Line,
}

impl Figure {
    /// A white `width x height` canvas whose plot area shows `x_range x y_range`.
    pub fn new(width: usize, height: usize, x_range: (f64, f64), y_range: (f64, f64)) -> Self {
        let widen = |(lo, hi): (f64, f64)| if hi > lo { (lo, hi) } else { (lo - 1.0, lo + 1.0) };
        let area = (90, 60, width.saturating_sub(30).max(100), height.saturating_sub(70).max(100));
        Self {
            width,
            height,
            pixels: vec![WHITE; width * height],
            area,
            x_range: widen(x_range),
            y_range: widen(y_range),
            legend_margin: 0,
        }
    }

    /// Pixel coordinates of a data point (fractional; y grows downwards).
    pub fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let (l, t, r, b) = self.area;
        let fx = (x - self.x_range.0) / (self.x_range.1 - self.x_range.0);
        let fy = (y - self.y_range.0) / (self.y_range.1 - self.y_range.0);
        (l as f64 + fx * (r - l) as f64, b as f64 - fy * (b - t) as f64)
    }

    fn blend(&mut self, x: i64, y: i64, c: Rgb, alpha: f64) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let p = &mut self.pixels[y as usize * self.width + x as usize];
        for (o, &n) in p.iter_mut().zip(&c) {
            *o = (*o as f64 * (1.0 - alpha) + n as f64 * alpha).round() as u8;
        }
    }

    fn in_area(&self, x: i64, y: i64) -> bool {
        let (l, t, r, b) = self.area;
        x >= l as i64 && x <= r as i64 && y >= t as i64 && y <= b as i64
    }

    fn hline(&mut self, x0: usize, x1: usize, y: usize, c: Rgb) {
        for x in x0..=x1 {
            self.blend(x as i64, y as i64, c, 1.0);
        }
    }

    fn vline(&mut self, x: usize, y0: usize, y1: usize, c: Rgb) {
        for y in y0..=y1 {
            self.blend(x as i64, y as i64, c, 1.0);
        }
    }

    /// Filled discs of `radius` pixels at the points `xy` (`[n, 2]` data coordinates),
    /// blended with opacity `alpha`; points outside the plot area are clipped.
    pub fn scatter(&mut self, xy: &[f32], color: Rgb, radius: f64, alpha: f64) {
        let r = radius.ceil() as i64;
        for p in xy.chunks_exact(2) {
            let (cx, cy) = self.to_px(p[0] as f64, p[1] as f64);
            for dy in -r..=r {
                for dx in -r..=r {
                    let (px, py) = (cx.round() as i64 + dx, cy.round() as i64 + dy);
                    let d2 = (px as f64 - cx).powi(2) + (py as f64 - cy).powi(2);
                    if d2 <= radius * radius && self.in_area(px, py) {
                        self.blend(px, py, color, alpha);
                    }
                }
            }
        }
    }

    /// A polyline through data points, about `width` pixels wide, clipped to the plot area.
    pub fn polyline(&mut self, pts: &[(f64, f64)], color: Rgb, width: f64) {
        for w in pts.windows(2) {
            let (a, b) = (self.to_px(w[0].0, w[0].1), self.to_px(w[1].0, w[1].1));
            let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
            for s in 0..=steps {
                let f = s as f64 / steps as f64;
                let (x, y) = (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1));
                let h = (width / 2.0).max(0.5);
                for dy in -(h.ceil() as i64)..=(h.ceil() as i64) {
                    for dx in -(h.ceil() as i64)..=(h.ceil() as i64) {
                        let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
                        if ((dx * dx + dy * dy) as f64) <= h * h && self.in_area(px, py) {
                            self.blend(px, py, color, 1.0);
                        }
                    }
                }
            }
        }
    }

    /// Text with its top-left corner at pixel (x, y), each font pixel `scale` pixels wide.
    pub fn text(&mut self, x: i64, y: i64, s: &str, color: Rgb, scale: usize) {
        for (i, ch) in s.chars().enumerate() {
            let glyph =
                font8x8::legacy::BASIC_LEGACY[if (ch as u32) < 128 { ch as usize } else { b'?' as usize }];
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                let px = x + ((i * 8 + col) * scale + sx) as i64;
                                let py = y + (row * scale + sy) as i64;
                                self.blend(px, py, color, 1.0);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Text rotated 90 degrees counter-clockwise (reading bottom to top), its bottom-left
    /// corner at pixel (x, y).
    fn text_vertical(&mut self, x: i64, y: i64, s: &str, color: Rgb, scale: usize) {
        for (i, ch) in s.chars().enumerate() {
            let glyph =
                font8x8::legacy::BASIC_LEGACY[if (ch as u32) < 128 { ch as usize } else { b'?' as usize }];
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                let px = x + (row * scale + sx) as i64;
                                let py = y - ((i * 8 + col) * scale + sy) as i64;
                                self.blend(px, py, color, 1.0);
                            }
                        }
                    }
                }
            }
        }
    }

    /// The frame, a light grid at the ticks, tick marks with labels, and axis labels.
    pub fn axes(&mut self, x_label: &str, y_label: &str) {
        let (l, t, r, b) = self.area;
        let xt = nice_ticks(self.x_range.0, self.x_range.1, 8);
        let yt = nice_ticks(self.y_range.0, self.y_range.1, 8);
        for &v in &xt {
            let px = self.to_px(v, 0.0).0.round() as usize;
            self.vline(px, t + 1, b - 1, GRID);
        }
        for &v in &yt {
            let py = self.to_px(0.0, v).1.round() as usize;
            self.hline(l + 1, r - 1, py, GRID);
        }
        self.hline(l, r, t, BLACK);
        self.hline(l, r, b, BLACK);
        self.vline(l, t, b, BLACK);
        self.vline(r, t, b, BLACK);
        for &v in &xt {
            let px = self.to_px(v, 0.0).0.round() as usize;
            self.vline(px, b, b + 6, BLACK);
            let s = tick_label(v, &xt);
            self.text(px as i64 - (s.len() * 8) as i64 / 2, b as i64 + 10, &s, BLACK, 1);
        }
        for &v in &yt {
            let py = self.to_px(0.0, v).1.round() as usize;
            self.hline(l - 6, l, py, BLACK);
            let s = tick_label(v, &yt);
            self.text(l as i64 - 10 - (s.len() * 8) as i64, py as i64 - 4, &s, BLACK, 1);
        }
        let cx = (l + r) as i64 / 2 - (x_label.len() * 16) as i64 / 2;
        self.text(cx, b as i64 + 26, x_label, BLACK, 2);
        let cy = (t + b) as i64 / 2 + (y_label.len() * 16) as i64 / 2;
        self.text_vertical(l as i64 - 80, cy, y_label, BLACK, 2);
    }

    /// A title centred above the plot area.
    pub fn title(&mut self, s: &str) {
        let (l, _, r, _) = self.area;
        let x = (l + r) as i64 / 2 - (s.len() * 16) as i64 / 2;
        self.text(x.max(0), 20, s, BLACK, 2);
    }

    /// Keep `px` pixels right of the plot area free for [`Figure::legend`], which then goes
    /// there instead of over the data.
    pub fn reserve_legend(&mut self, px: usize) {
        self.legend_margin = px;
        self.area.2 = self.width.saturating_sub(30 + px).max(self.area.0 + 100);
    }

    /// A boxed legend: a marker and a label per entry, right of the plot area when space was
    /// reserved for it, else in the plot area's top-right corner.
    pub fn legend(&mut self, entries: &[(String, Rgb, Mark)]) {
        if entries.is_empty() {
            return;
        }
        let (_, t, r, _) = self.area;
        let line = 20usize;
        let text_w = entries.iter().map(|(s, _, _)| s.chars().count()).max().unwrap_or(0) * 16;
        let (w, h) = (text_w + 44, entries.len() * line + 12);
        let (x0, y0) = if self.legend_margin > 0 { (r + 12, t) } else { (r.saturating_sub(w + 10), t + 10) };
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.blend(x as i64, y as i64, WHITE, 0.85);
            }
        }
        self.hline(x0, x0 + w, y0, BLACK);
        self.hline(x0, x0 + w, y0 + h, BLACK);
        self.vline(x0, y0, y0 + h, BLACK);
        self.vline(x0 + w, y0, y0 + h, BLACK);
        for (i, (label, c, mark)) in entries.iter().enumerate() {
            let cy = (y0 + 6 + i * line + line / 2) as i64;
            match mark {
                Mark::Dot => {
                    for dy in -5i64..=5 {
                        for dx in -5i64..=5 {
                            if dx * dx + dy * dy <= 25 {
                                self.blend(x0 as i64 + 18 + dx, cy + dy, *c, 1.0);
                            }
                        }
                    }
                }
                Mark::Line => self.hline(x0 + 8, x0 + 28, cy as usize, *c),
            }
            self.text(x0 as i64 + 34, cy - 8, label, BLACK, 2);
        }
    }

    /// The PNG bytes of the canvas.
    pub fn to_png(&self) -> std::result::Result<Vec<u8>, png::EncodingError> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header()?;
            let flat: Vec<u8> = self.pixels.iter().flatten().copied().collect();
            w.write_image_data(&flat)?;
        }
        Ok(out)
    }

    /// Write the PNG to `path` through a temporary name.
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_png().map_err(|e| Error::io(path, std::io::Error::other(e.to_string())))?;
        crate::output::write_file_atomic(path, &bytes)
    }
}

/// About `target` round tick values (steps 1, 2 or 5 x 10^k) inside `[lo, hi]`.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) || !lo.is_finite() || !hi.is_finite() {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

/// A tick value with just enough decimals to tell neighbouring ticks apart.
fn tick_label(v: f64, ticks: &[f64]) -> String {
    let step = if ticks.len() > 1 { (ticks[1] - ticks[0]).abs() } else { 1.0 };
    let dec = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    let s = format!("{v:.dec$}");
    if s.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') {
        format!("{:.dec$}", 0.0)
    } else {
        s
    }
}

/// Bounds of the points `xy` (`[n, 2]`) over several sets, padded by `pad` of the span.
pub fn bounds_2d(sets: &[&[f32]], pad: f64) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in sets.iter().flat_map(|s| s.chunks_exact(2)) {
        let (x, y) = (p[0] as f64, p[1] as f64);
        if x.is_finite() && y.is_finite() {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
    }
    if !x0.is_finite() {
        return ((-1.0, 1.0), (-1.0, 1.0));
    }
    let (px, py) = ((x1 - x0).max(1e-9) * pad, (y1 - y0).max(1e-9) * pad);
    ((x0 - px, x1 + px), (y0 - py, y1 + py))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_inside() {
        assert_eq!(nice_ticks(-3.2, 3.2, 8), vec![-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0]);
        let t = nice_ticks(0.0, 0.37, 8);
        assert_eq!(t.len(), 8);
        assert!((t[1] - 0.05).abs() < 1e-12);
        assert_eq!(tick_label(0.05, &t), "0.05");
        assert_eq!(tick_label(-0.0, &t), "0.00");
    }

    #[test]
    fn png_has_the_size_and_marks() {
        let mut f = Figure::new(320, 240, (0.0, 1.0), (0.0, 1.0));
        f.axes("x", "y");
        f.scatter(&[0.5, 0.5], [255, 0, 0], 3.0, 1.0);
        let (cx, cy) = f.to_px(0.5, 0.5);
        assert_eq!(f.pixels[cy.round() as usize * 320 + cx.round() as usize], [255, 0, 0]);
        let png = f.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        assert_eq!(u32::from_be_bytes(png[16..20].try_into().unwrap()), 320);
    }
}
