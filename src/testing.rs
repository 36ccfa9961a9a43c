//! Test support shared by the in-crate unit tests and the integration tests in `tests/`: the one
//! comparison of numeric outputs ([`assert_close`]), the named tolerances ([`tol`]) and the CPU
//! engine's ops shaped as the GPU kernels see them ([`ops`], the kernels' references).
//!
//! The comparison fails on any non-finite value (on either side) and on a length mismatch, so an
//! all-NaN output can never pass as "error 0" (folding with `f64::max` drops NaN). It is not part
//! of the library's API.

pub mod ops;

/// A number the comparison reads as f64.
pub trait Num: Copy {
    /// The value as f64.
    fn f64(self) -> f64;
}

impl Num for f32 {
    fn f64(self) -> f64 {
        self as f64
    }
}

impl Num for f64 {
    fn f64(self) -> f64 {
        self
    }
}

/// The suite's tolerances, one place (`docs/architecture.md`, "Testing", says why each number).
pub mod tol {
    /// CPU engine in f64 against the naive f64 reading of docs/formats.md, "Model files" (`nn::reference`):
    /// only summation order differs.
    pub const F64_NAIVE: f64 = 1e-12;
    /// CPU engine in f32 against the same engine in f64 (forward, `max|a-b| / max|b|`).
    pub const F32_ENGINE: f64 = 1e-5;
    /// CPU backward in f32 against f64, per tensor (denominator floored at 1e-3 of the largest
    /// gradient).
    pub const F32_GRAD: f64 = 1e-4;
    /// A GPU f32 kernel or network evaluation against the CPU engine.
    pub const GPU_F32: f64 = 1e-4;
    /// A GPU f16 kernel or network evaluation (f16 operands, f32 accumulation).
    pub const GPU_F16: f64 = 1e-2;
    /// GPU f16 whole reverse chains (12 steps): each step's f16 network error feeds the next.
    pub const GPU_F16_CHAIN: f64 = 2e-2;
    /// The relative perturbation of every weight that measures a chain's own conditioning (about
    /// f32's unit roundoff, 6e-8): how far the CPU engine moves under it is how far any two
    /// correct f32 engines may be apart.
    pub const PERTURB: f64 = 1e-7;
    /// GPU f32 chains against the CPU engine where the chain amplifies rounding (classifier
    /// guidance: the VJP fed back into x, a confident surrogate's gradient, a noise or velocity
    /// network's conversion by `1 / a_t`, up to 12 in the tested window): held to this many
    /// times what [`PERTURB`] moves the CPU engine, and never less than [`GPU_F32`]. Measured
    /// over 426 guided chains (10 seeds): the GPU's error was at most 4.6 times the
    /// conditioning, and at most 3.1 times where the conditioning passed 1e-5 (eps DDPM CG,
    /// 1.8e-3 against a conditioning of 2.9e-3 on the seed that failed a fixed 1e-3).
    pub const GPU_F32_CONDITIONED: f64 = 10.0;
    /// A chain that [`PERTURB`] moves further than this is too ill-conditioned to tell engines
    /// apart on: the test's job is wrong, not the engine.
    pub const ILL_CONDITIONED: f64 = 1e-2;
    /// One GPU prior draw or reverse move against `process::reverse_step` in f32 from the same
    /// state: a few f32 roundings and the device's own `log`, `sqrt` and `cos`.
    pub const GPU_MOVE: f64 = 1e-5;
    /// CPU reduced precision (bf16 / f16 GEMM operands, f32 sums) against f32, one network
    /// evaluation: bf16's unit roundoff 2^-9 = 2e-3 on every GEMM input of the network.
    pub const CPU_REDUCED: f64 = 1e-2;
    /// One CPU reduced-precision GEMM against the f64 sum of the same rounded operands' exact
    /// products: only the f32 additions differ (K up to 1024).
    pub const CPU_REDUCED_GEMM: f64 = 1e-5;
    /// CPU reduced-precision whole chains (8 steps, small random networks) against f32.
    pub const CPU_REDUCED_CHAIN: f64 = 5e-2;
    /// The device's Philox normals (Box–Muller in f32) against `rng`'s f64 ones, absolute.
    pub const GPU_NORMALS_ABS: f64 = 1e-6;
}

/// The largest of `values`, with NaN winning (reported as infinity): unlike folding with
/// `f64::max`, a NaN anywhere cannot disappear.
pub fn worst(values: impl IntoIterator<Item = f64>) -> f64 {
    let mut w = 0.0f64;
    for v in values {
        if v.is_nan() {
            return f64::INFINITY;
        }
        if v > w {
            w = v;
        }
    }
    w
}

/// `max|got - want| / max(max|want|, floor)`; infinity when any value on either side is not
/// finite. Panics when the lengths differ.
pub fn rel_err_floor<A: Num, B: Num>(got: &[A], want: &[B], floor: f64) -> f64 {
    assert_eq!(got.len(), want.len(), "compared outputs have different lengths");
    let mut num = 0.0f64;
    let mut den = floor;
    for (&g, &w) in got.iter().zip(want) {
        let (g, w) = (g.f64(), w.f64());
        if !g.is_finite() || !w.is_finite() {
            return f64::INFINITY;
        }
        num = num.max((g - w).abs());
        den = den.max(w.abs());
    }
    if den == 0.0 {
        num
    } else {
        num / den
    }
}

/// `max|got - want| / max|want|` (the absolute error when `want` is all zero); infinity when any
/// value is not finite. Panics when the lengths differ.
pub fn rel_err<A: Num, B: Num>(got: &[A], want: &[B]) -> f64 {
    rel_err_floor(got, want, 0.0)
}

/// The first non-finite value of `v`, as (index, value).
fn first_non_finite<A: Num>(v: &[A]) -> Option<(usize, f64)> {
    v.iter().map(|x| x.f64()).enumerate().find(|(_, x)| !x.is_finite())
}

/// Assert `got` matches `want` to `max|got - want| / max(max|want|, floor) <= tol`, failing on any
/// non-finite value and on a length mismatch; returns the relative error. `what` names the
/// comparison in the panic message.
pub fn assert_close_floor<A: Num, B: Num>(got: &[A], want: &[B], tol: f64, floor: f64, what: &str) -> f64 {
    assert_eq!(
        got.len(),
        want.len(),
        "{what}: shape mismatch, {} values against {} expected",
        got.len(),
        want.len()
    );
    if let Some((i, v)) = first_non_finite(got) {
        panic!("{what}: non-finite output {v} at index {i}");
    }
    if let Some((i, v)) = first_non_finite(want) {
        panic!("{what}: non-finite expected value {v} at index {i}");
    }
    let e = rel_err_floor(got, want, floor);
    assert!(e <= tol, "{what}: max relative error {e:.3e} exceeds {tol:.1e}");
    e
}

/// [`assert_close_floor`] with no floor: `max|got - want| / max|want| <= tol`.
pub fn assert_close<A: Num, B: Num>(got: &[A], want: &[B], tol: f64, what: &str) -> f64 {
    assert_close_floor(got, want, tol, 0.0, what)
}

/// Assert every value of `v` is finite.
pub fn assert_finite<A: Num>(v: &[A], what: &str) {
    if let Some((i, x)) = first_non_finite(v) {
        panic!("{what}: non-finite value {x} at index {i}");
    }
}

/// The variance, per dimension, a reverse chain over `timesteps` (descending, ending at t = 0)
/// must end with when the data mode is `N(m, s^2)` and the denoiser is its exact (affine)
/// posterior mean, starting from `N(mu, sigma^2)`: `Var_T = sigma^2`, `Var_s = k^2 Var_t + v`.
/// The coefficients are written from the papers with `abar` alone, independent of
/// `process::StepCoeffs`: `ddpm` is Ho et al.'s posterior `q(x_s | x_t, x_0)` of the strided chain
/// (eq. 6-7 with `alpha = abar_t / abar_s`), otherwise DDIM with eta 0 (Song et al. eq. 12:
/// `x_s = sqrt(abar_s) xhat_0 + sqrt(1 - abar_s) epshat`). The mode shift `mu` only moves means.
pub fn exact_chain_variance(
    abar: impl Fn(usize) -> f64,
    timesteps: &[usize],
    ddpm: bool,
    s: f64,
    sigma: f64,
) -> f64 {
    let mut v = sigma * sigma;
    for (i, &t) in timesteps.iter().enumerate() {
        let to = timesteps.get(i + 1).copied().unwrap_or(0);
        let (at, ats) = (abar(t), abar(to));
        // slope of E[x_0 | x_t] in x_t for x_t = sqrt(abar) x_0 + ... + sqrt(1 - abar) sigma eps
        let g = at.sqrt() * s * s / (at * s * s + (1.0 - at) * sigma * sigma);
        let (k, added) = if ddpm {
            let beta = 1.0 - at / ats;
            let c_x0 = ats.sqrt() * beta / (1.0 - at);
            let c_xt = (at / ats).sqrt() * (1.0 - ats) / (1.0 - at);
            (c_x0 * g + c_xt, (1.0 - ats) / (1.0 - at) * beta * sigma * sigma)
        } else {
            let e = ((1.0 - ats) / (1.0 - at)).sqrt();
            (ats.sqrt() * g + e * (1.0 - at.sqrt() * g), 0.0)
        };
        v = k * k * v + added;
    }
    v
}

/// Whether this is a CI run: `CI` set to anything but empty, `0` or `false` (CI services set
/// `CI=true`).
pub fn under_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| !matches!(v.trim().to_ascii_lowercase().as_str(), "" | "0" | "false"))
}

/// Skip the rest of a test, saying why on stderr; under CI ([`under_ci`]) a skip is a failure,
/// so this panics instead. Call it and return.
pub fn skip(why: &str) {
    if under_ci() {
        panic!("CI must not skip tests, but this one would: {why}");
    }
    eprintln!("skipped: {why}");
}

/// Every sample of `req` through a [`crate::sampler::Sampler`] on `backend`, in global index
/// order (data units): the run-and-collect loop tests share.
pub fn collect_samples(
    spec: &crate::sampler::ModelSpec,
    backend: &mut dyn crate::backend::Backend,
    req: &crate::sampler::Request,
) -> crate::Result<Vec<f32>> {
    let mut out = Vec::new();
    crate::sampler::Sampler::new(spec, backend).run(
        req,
        &mut |blk| {
            out.extend_from_slice(blk.samples);
            Ok(())
        },
        &mut |_| {},
    )?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nan_and_infinity_never_compare_close() {
        assert_eq!(rel_err(&[f32::NAN, 1.0], &[1.0f64, 1.0]), f64::INFINITY);
        assert_eq!(rel_err(&[1.0f64], &[f64::INFINITY]), f64::INFINITY);
        assert_eq!(worst([0.5, f64::NAN, 0.1]), f64::INFINITY);
        assert_eq!(worst([0.5, 0.1]), 0.5);
        for bad in [vec![f32::NAN; 3], vec![1.0, f32::INFINITY, 1.0]] {
            let r = std::panic::catch_unwind(|| assert_close(&bad, &[1.0f32; 3], 1.0, "bad"));
            assert!(r.is_err(), "{bad:?} passed");
        }
        let r = std::panic::catch_unwind(|| assert_close(&[1.0f32; 3], &[f64::NAN; 3], 1.0, "bad want"));
        assert!(r.is_err());
    }

    #[test]
    #[should_panic(expected = "shape mismatch")]
    fn length_mismatch_fails() {
        assert_close(&[1.0f32, 2.0], &[1.0f32], 1.0, "short");
    }

    #[test]
    fn reports_the_relative_error() {
        let e = assert_close(&[1.0f32, 2.1], &[1.0f64, 2.0], 0.06, "close");
        assert!((e - 0.05).abs() < 1e-6);
        assert!(std::panic::catch_unwind(|| assert_close(&[2.1f32], &[2.0f64], 0.04, "far")).is_err());
        // an all-zero reference measures absolute error; a floor bounds the denominator below
        assert!((rel_err(&[1e-3f64], &[0.0f64]) - 1e-3).abs() < 1e-15);
        assert!((rel_err_floor(&[1e-3f64], &[0.0f64], 0.5) - 2e-3).abs() < 1e-15);
    }
}
