//! The path in a smooth orthonormal basis (task `drive-smooth`).
//!
//! Each axis of the 80 positions `p_1..p_80` (steps 1..=80; `p_0 = 0`, the ego's start) is
//! written in the orthonormal DST-VII basis
//! `b_k(n) = sqrt(4 / (2N + 1)) sin(pi n (2k + 1) / (2N + 1))`, `n = 1..=N`, `k = 0..N`,
//! `N = 80`, whose every function vanishes at `n = 0` (the path starts at the ego) and is flat
//! at the far end (the path may end anywhere). Coefficient k oscillates k + 1/2 times over the
//! horizon, so the data's spread falls fast with k (157 m at k = 0, 0.5 m at k = 10, 4e-4 m at
//! k = 79 along the road). The per-coordinate normaliser then scales a model's error in
//! coefficient k by that spread: an error stays smooth, where on raw positions (`drive-xy`) the
//! same normalised error is independent from step to step and makes every move's heading noisy.
//!
//! The sample interleaves the axes by frequency, `[c_x0, c_y0, c_x1, c_y1, ...]`, so a
//! transformer token of 8 numbers holds 4 consecutive frequencies. The transform is exactly
//! orthogonal (its inverse is its transpose), so the coefficients of a path read back to the
//! same path up to rounding.

use std::sync::OnceLock;

use super::dynamics::STEPS;

/// The basis `[n * STEPS + k] = b_k(n + 1)`.
fn basis() -> &'static [f64] {
    static B: OnceLock<Vec<f64>> = OnceLock::new();
    B.get_or_init(|| {
        let n = STEPS as f64;
        let scale = (4.0 / (2.0 * n + 1.0)).sqrt();
        let mut b = vec![0.0; STEPS * STEPS];
        for i in 0..STEPS {
            for k in 0..STEPS {
                let arg = std::f64::consts::PI * (i + 1) as f64 * (2 * k + 1) as f64 / (2.0 * n + 1.0);
                b[i * STEPS + k] = scale * arg.sin();
            }
        }
        b
    })
}

/// The coefficients `[c_x0, c_y0, ...]` of positions `[x_1, y_1, ..., x_80, y_80]`.
pub fn coefficients_of_positions<F: Copy + Into<f64>>(xy: &[F]) -> Vec<f64> {
    let b = basis();
    let mut c = vec![0.0; 2 * STEPS];
    for i in 0..STEPS {
        let (x, y) = (xy[2 * i].into(), xy[2 * i + 1].into());
        let row = &b[i * STEPS..(i + 1) * STEPS];
        for k in 0..STEPS {
            c[2 * k] += row[k] * x;
            c[2 * k + 1] += row[k] * y;
        }
    }
    c
}

/// The positions `[x_1, y_1, ...]` of coefficients `[c_x0, c_y0, ...]`: the transpose of
/// [`coefficients_of_positions`], which is also its inverse. Applied to a gradient with
/// respect to the positions it gives the gradient with respect to the coefficients
/// (and the other way round), the map being orthogonal.
pub fn positions_of_coefficients<F: Copy + Into<f64>>(c: &[F]) -> Vec<f64> {
    let b = basis();
    let mut xy = vec![0.0; 2 * STEPS];
    for i in 0..STEPS {
        let row = &b[i * STEPS..(i + 1) * STEPS];
        let (mut x, mut y) = (0.0, 0.0);
        for k in 0..STEPS {
            x += row[k] * c[2 * k].into();
            y += row[k] * c[2 * k + 1].into();
        }
        xy[2 * i] = x;
        xy[2 * i + 1] = y;
    }
    xy
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_basis_is_orthonormal_and_the_transform_inverts() {
        let b = basis();
        for k in 0..STEPS {
            for l in 0..STEPS {
                let dot: f64 = (0..STEPS).map(|i| b[i * STEPS + k] * b[i * STEPS + l]).sum();
                let want = if k == l { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-12, "<b_{k}, b_{l}> = {dot}");
            }
        }
        let xy: Vec<f64> = (0..2 * STEPS).map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.7 + i as f64).collect();
        let back = positions_of_coefficients(&coefficients_of_positions(&xy));
        for (a, b) in xy.iter().zip(&back) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
    }

    #[test]
    fn a_smooth_path_has_small_high_coefficients() {
        // a constant-speed quarter circle of radius 40 m
        let xy: Vec<f64> = (1..=STEPS)
            .flat_map(|n| {
                let a = n as f64 / STEPS as f64 * std::f64::consts::FRAC_PI_2;
                [40.0 * a.sin(), 40.0 * (1.0 - a.cos())]
            })
            .collect();
        let c = coefficients_of_positions(&xy);
        let low = c[0].hypot(c[1]);
        let high = c[2 * 40..].iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(high < 1e-3 * low, "low {low}, high {high}");
    }
}
