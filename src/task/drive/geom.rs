//! Plane geometry for the drive task: points, polylines with arc length, rotated boxes
//! (separating-axis overlap) and point-in-polygon.

/// A point or vector in metres.
pub type P2 = [f64; 2];

/// `a + b`.
pub fn add(a: P2, b: P2) -> P2 {
    [a[0] + b[0], a[1] + b[1]]
}

/// `a - b`.
pub fn sub(a: P2, b: P2) -> P2 {
    [a[0] - b[0], a[1] - b[1]]
}

/// `s a`.
pub fn scale(a: P2, s: f64) -> P2 {
    [a[0] * s, a[1] * s]
}

/// Dot product.
pub fn dot(a: P2, b: P2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// Euclidean length.
pub fn norm(a: P2) -> f64 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}

/// The unit vector at angle `theta`.
pub fn dir(theta: f64) -> P2 {
    [theta.cos(), theta.sin()]
}

/// Rotation by `k` quarter turns counter-clockwise, exact (no rounding).
pub fn rot90(p: P2, k: usize) -> P2 {
    match k % 4 {
        0 => p,
        1 => [-p[1], p[0]],
        2 => [-p[0], -p[1]],
        _ => [p[1], -p[0]],
    }
}

/// A polyline with cumulative arc length; evaluated beyond its ends by extending the first
/// and last segments.
#[derive(Clone, Debug, PartialEq)]
pub struct Polyline {
    /// Vertices (at least two, consecutive ones distinct).
    pub pts: Vec<P2>,
    /// Arc length at each vertex (`s[0] = 0`).
    pub s: Vec<f64>,
}

impl Polyline {
    /// The polyline through `pts`; repeated points are dropped.
    pub fn new(pts: Vec<P2>) -> Self {
        let mut clean: Vec<P2> = Vec::with_capacity(pts.len());
        for p in pts {
            if clean.last().is_none_or(|&q| norm(sub(p, q)) > 1e-9) {
                clean.push(p);
            }
        }
        assert!(clean.len() >= 2, "a polyline needs two distinct points");
        let mut s = vec![0.0; clean.len()];
        for i in 1..clean.len() {
            s[i] = s[i - 1] + norm(sub(clean[i], clean[i - 1]));
        }
        Self { pts: clean, s }
    }

    /// Total length.
    pub fn length(&self) -> f64 {
        *self.s.last().expect("non-empty")
    }

    /// Position and heading at arc length `s`.
    pub fn at(&self, s: f64) -> (P2, f64) {
        let n = self.pts.len();
        let i = match self.s.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.clamp(1, n - 1) - 1,
        };
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let d = sub(b, a);
        let len = self.s[i + 1] - self.s[i];
        (add(a, scale(d, (s - self.s[i]) / len)), d[1].atan2(d[0]))
    }

    /// Arc length of the point nearest to `p` among arc lengths in `[s_min, s_min + window]`.
    pub fn project(&self, p: P2, s_min: f64, window: f64) -> f64 {
        let first = match self.s.binary_search_by(|v| v.total_cmp(&s_min)) {
            Ok(i) | Err(i) => i.saturating_sub(1),
        };
        let mut best = (f64::INFINITY, s_min);
        for i in first..self.pts.len() - 1 {
            if self.s[i] > s_min + window {
                break;
            }
            let (a, b) = (self.pts[i], self.pts[i + 1]);
            let d = sub(b, a);
            let len = self.s[i + 1] - self.s[i];
            let lo = ((s_min - self.s[i]) / len).max(0.0);
            let f = (dot(sub(p, a), d) / (len * len)).clamp(lo.min(1.0), 1.0);
            let dist = norm(sub(p, add(a, scale(d, f))));
            if dist < best.0 {
                best = (dist, self.s[i] + f * len);
            }
        }
        best.1
    }

    /// `n >= 2` points evenly spaced in arc length over `[s0, s1]`.
    pub fn resample(&self, s0: f64, s1: f64, n: usize) -> Vec<P2> {
        (0..n).map(|i| self.at(s0 + (s1 - s0) * i as f64 / (n - 1) as f64).0).collect()
    }
}

/// Corners of a `length x width` box centred at `c` with heading `theta`, counter-clockwise
/// from the front-left.
pub fn box_corners(c: P2, theta: f64, length: f64, width: f64) -> [P2; 4] {
    let (f, l) = (dir(theta), dir(theta + std::f64::consts::FRAC_PI_2));
    let (hf, hl) = (scale(f, length / 2.0), scale(l, width / 2.0));
    [add(add(c, hf), hl), add(sub(c, hf), hl), sub(sub(c, hf), hl), sub(add(c, hf), hl)]
}

/// Overlap tolerance: boxes whose projections overlap by less than this (touching) are apart.
pub const TOUCH_EPS: f64 = 1e-9;

/// True when two rectangles (corners in order) overlap with positive area: no separating
/// axis among the four edge normals; touching boxes do not overlap.
pub fn boxes_overlap(a: &[P2; 4], b: &[P2; 4]) -> bool {
    // Bounding circles first (diagonals through the centres): most pairs are far apart.
    let (ca, cb) = (scale(add(a[0], a[2]), 0.5), scale(add(b[0], b[2]), 0.5));
    let reach = 0.5 * (norm(sub(a[0], a[2])) + norm(sub(b[0], b[2])));
    let d = sub(ca, cb);
    if dot(d, d) > reach * reach * (1.0 + 1e-9) {
        return false;
    }
    for poly in [a, b] {
        for e in 0..2 {
            let d = sub(poly[e + 1], poly[e]);
            let axis = [-d[1], d[0]];
            let n = norm(axis);
            let proj = |q: &[P2; 4]| {
                q.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &p| {
                    let v = dot(p, axis) / n;
                    (lo.min(v), hi.max(v))
                })
            };
            let (pa, pb) = (proj(a), proj(b));
            if pa.1.min(pb.1) - pa.0.max(pb.0) <= TOUCH_EPS {
                return false;
            }
        }
    }
    true
}

/// Point-in-polygon by the crossing number (any simple polygon, either orientation).
pub fn point_in_polygon(p: P2, poly: &[P2]) -> bool {
    let mut inside = false;
    let n = poly.len();
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
            if p[0] < x {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// Axis-aligned bounds `(min, max)` of a point set.
pub fn bounds(pts: &[P2]) -> (P2, P2) {
    pts.iter().fold(([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]), |(lo, hi), p| {
        ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
    })
}

/// A drivable area: a union of simple polygons with their bounding boxes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Area {
    /// The polygons.
    pub polys: Vec<Vec<P2>>,
    boxes: Vec<(P2, P2)>,
}

impl Area {
    /// Add a polygon to the union.
    pub fn push(&mut self, poly: Vec<P2>) {
        self.boxes.push(bounds(&poly));
        self.polys.push(poly);
    }

    /// True when `p` lies inside some polygon.
    pub fn contains(&self, p: P2) -> bool {
        self.polys.iter().zip(&self.boxes).any(|(poly, (lo, hi))| {
            p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1] && point_in_polygon(p, poly)
        })
    }
}
