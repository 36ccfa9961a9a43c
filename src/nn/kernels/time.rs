//! The unet1d's sinusoidal time embedding (docs/formats.md, "unet1d"): diffusers'
//! `get_timestep_embedding` with `flip_sin_to_cos = False` and `downscale_freq_shift = 1`.

use crate::nn::Scalar;

/// The embedding of diffusers' 0-based step `k` (dmc's `t - 1`) into `out` (`E = out.len()`, even,
/// at least 4): `f_j = exp(-ln(10000) j / (E/2 - 1))`, `out = [sin(k f_j)]_j ++ [cos(k f_j)]_j`.
/// Computed in f64 and rounded once to `F`.
pub fn unet_time_embedding<F: Scalar>(k: usize, out: &mut [F]) {
    assert!(
        out.len() % 2 == 0 && out.len() >= 4,
        "unet1d time embedding: width {} must be even and at least 4",
        out.len()
    );
    let half = out.len() / 2;
    let (sin, cos) = out.split_at_mut(half);
    for j in 0..half {
        let f = (-(10000f64.ln()) * j as f64 / (half as f64 - 1.0)).exp();
        let (s, c) = (k as f64 * f).sin_cos();
        sin[j] = F::from_f64(s);
        cos[j] = F::from_f64(c);
    }
}
