//! The float types the CPU reference engine computes in (docs/architecture.md, "Engines": f32, and f64 for
//! tests), with their GEMM entry through `matrixmultiply`.

use std::fmt::Debug;

use num_traits::Float;

use super::reduced::{Reduced, ReducedGemm};

/// A float the engine computes in: f32 (production) or f64 (the oracle in tests).
pub trait Scalar: Float + Send + Sync + Default + Debug + 'static {
    /// `C <- alpha A B + beta C` with `A [m,k]`, `B [k,n]`, `C [m,n]` read through element strides
    /// (row stride, column stride) from the start of each slice, so a transposed operand costs
    /// nothing. With `beta = 0` the old contents of `C` are not read (NaN in C is harmless).
    ///
    /// Panics if a stride pattern reaches outside its slice.
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: &[Self],
        rsa: usize,
        csa: usize,
        b: &[Self],
        rsb: usize,
        csb: usize,
        beta: Self,
        c: &mut [Self],
        rsc: usize,
        csc: usize,
    );

    /// The nearest value of this type to `v`.
    fn from_f64(v: f64) -> Self;

    /// The value as f64 (exact for f32 and f64).
    fn to_f64(self) -> f64;

    /// `e^x` for the activations (silu, gelu): branch-free and vectorisable for f32 (within 2 ulp
    /// of the true value for the range that matters, saturating to the ends of f32's normal
    /// range beyond), the standard `exp` for f64.
    fn act_exp(self) -> Self;

    /// `dst = src` rounded as the reduced-precision GEMM `g` rounds its input activations
    /// (docs/method.md, "Reduced precision"): f32 by `g`'s kernel, f64 (the oracle) in one
    /// rounding from f64.
    fn round_activations(g: &ReducedGemm, src: &[Self], dst: &mut [Self]);

    /// A weight rounded to `ty` (nearest, ties to even, one rounding).
    fn round_weight(ty: Reduced, v: Self) -> Self;

    /// Run `f` on this thread's scratch of `n` numbers (contents unspecified), so that per-call
    /// buffers of the reduced GEMM allocate nothing once warm.
    fn with_scratch<R>(n: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
}

/// Branch-free `e^x` in f32 (Cephes `expf` polynomial with the round-by-magic-number range
/// reduction, so SSE2 vectorises it): `x` clamped to `[-87.3, 88.3]`, NaN kept.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = x.clamp(-87.3, 88.3);
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = 1.987_569_1e-4f32;
    let p = p * r + 1.398_2e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    let k = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32; // n as an integer
    e * f32::from_bits(((k + 127) as u32) << 23)
}

/// The last index `+ 1` a `[r, c]` stride pattern touches (0 for an empty matrix).
#[inline]
fn extent(r: usize, c: usize, rs: usize, cs: usize) -> usize {
    if r == 0 || c == 0 {
        0
    } else {
        (r - 1) * rs + (c - 1) * cs + 1
    }
}

#[inline]
#[allow(clippy::too_many_arguments)]
fn check_bounds(
    m: usize,
    k: usize,
    n: usize,
    (la, rsa, csa): (usize, usize, usize),
    (lb, rsb, csb): (usize, usize, usize),
    (lc, rsc, csc): (usize, usize, usize),
) {
    assert!(extent(m, k, rsa, csa) <= la, "gemm: A [{m},{k}] strides ({rsa},{csa}) exceed its {la} elements");
    assert!(extent(k, n, rsb, csb) <= lb, "gemm: B [{k},{n}] strides ({rsb},{csb}) exceed its {lb} elements");
    assert!(extent(m, n, rsc, csc) <= lc, "gemm: C [{m},{n}] strides ({rsc},{csc}) exceed its {lc} elements");
}

macro_rules! impl_scalar {
    ($t:ty, $gemm:path, $exp:path, $round_act:expr, $round_w:expr) => {
        impl Scalar for $t {
            #[inline]
            fn gemm(
                m: usize,
                k: usize,
                n: usize,
                alpha: Self,
                a: &[Self],
                rsa: usize,
                csa: usize,
                b: &[Self],
                rsb: usize,
                csb: usize,
                beta: Self,
                c: &mut [Self],
                rsc: usize,
                csc: usize,
            ) {
                if m == 0 || n == 0 {
                    return;
                }
                check_bounds(m, k, n, (a.len(), rsa, csa), (b.len(), rsb, csb), (c.len(), rsc, csc));
                // SAFETY: every element each stride pattern reaches lies inside its slice (checked
                // above), C is borrowed exclusively, and matrixmultiply runs single-threaded here
                // (the `threading` feature is off), so overlapping C strides cannot race.
                unsafe {
                    $gemm(
                        m,
                        k,
                        n,
                        alpha,
                        a.as_ptr(),
                        rsa as isize,
                        csa as isize,
                        b.as_ptr(),
                        rsb as isize,
                        csb as isize,
                        beta,
                        c.as_mut_ptr(),
                        rsc as isize,
                        csc as isize,
                    )
                }
            }
            #[inline]
            fn from_f64(v: f64) -> Self {
                v as $t
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn act_exp(self) -> Self {
                $exp(self)
            }
            #[inline]
            fn round_activations(g: &ReducedGemm, src: &[Self], dst: &mut [Self]) {
                $round_act(g, src, dst)
            }
            #[inline]
            fn round_weight(ty: Reduced, v: Self) -> Self {
                $round_w(ty, v)
            }
            fn with_scratch<R>(n: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
                thread_local! {
                    static SCRATCH: std::cell::RefCell<Vec<$t>> = const { std::cell::RefCell::new(Vec::new()) };
                }
                SCRATCH.with_borrow_mut(|v| {
                    if v.len() < n {
                        v.resize(n, 0.0);
                    }
                    f(&mut v[..n])
                })
            }
        }
    };
}

impl_scalar!(
    f32,
    matrixmultiply::sgemm,
    exp_f32,
    |g: &ReducedGemm, src: &[f32], dst: &mut [f32]| g.round_activations(src, dst),
    |ty: Reduced, v: f32| ty.round(v)
);
impl_scalar!(
    f64,
    matrixmultiply::dgemm,
    f64::exp,
    |g: &ReducedGemm, src: &[f64], dst: &mut [f64]| {
        dst.iter_mut().zip(src).for_each(|(d, &s)| *d = g.ty.round_f64(s))
    },
    |ty: Reduced, v: f64| ty.round_f64(v)
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::PhiloxStream;

    fn naive(m: usize, k: usize, n: usize, a: &[f64], b: &[f64]) -> Vec<f64> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|l| a[i * k + l] * b[l * n + j]).sum();
            }
        }
        c
    }

    #[test]
    fn gemm_transposed_strides_and_beta() {
        let (m, k, n) = (5, 7, 3);
        let mut r = PhiloxStream::new(3, 1);
        let a: Vec<f64> = (0..m * k).map(|_| r.normal()).collect();
        let b: Vec<f64> = (0..k * n).map(|_| r.normal()).collect();
        // bt = B^T stored [n, k]; read B through strides (1, k)
        let mut bt = vec![0.0; n * k];
        for l in 0..k {
            for j in 0..n {
                bt[j * k + l] = b[l * n + j];
            }
        }
        let want = naive(m, k, n, &a, &b);
        let mut c = vec![1.0; m * n];
        f64::gemm(m, k, n, 1.0, &a, k, 1, &bt, 1, k, 1.0, &mut c, n, 1);
        for (x, w) in c.iter().zip(&want) {
            assert!((x - (w + 1.0)).abs() < 1e-12);
        }
        let mut c32 = vec![f32::NAN; m * n];
        let a32: Vec<f32> = a.iter().map(|&v| v as f32).collect();
        let bt32: Vec<f32> = bt.iter().map(|&v| v as f32).collect();
        f32::gemm(m, k, n, 2.0, &a32, k, 1, &bt32, 1, k, 0.0, &mut c32, n, 1);
        for (x, w) in c32.iter().zip(&want) {
            assert!((*x as f64 - 2.0 * w).abs() < 1e-4, "{x} vs {}", 2.0 * w);
        }
    }

    #[test]
    fn exp_f32_is_accurate_and_saturates() {
        let mut errs = Vec::new();
        let mut x = -87.0f32;
        while x < 88.0 {
            let want = (x as f64).exp();
            errs.push(((exp_f32(x) as f64) - want).abs() / want);
            x += 0.0137;
        }
        // NaN-aware: a NaN from exp_f32 makes `worst` infinite instead of vanishing in a max
        let worst = crate::testing::worst(errs);
        assert!(worst < 2.5e-7, "worst relative error {worst}");
        assert_eq!(exp_f32(0.0), 1.0);
        assert!(exp_f32(-1e4) > 0.0 && exp_f32(-1e4) < 1e-37);
        assert!(exp_f32(1e4).is_finite() && exp_f32(1e4) > 1e38);
        assert!(exp_f32(f32::NAN).is_nan());
    }

    #[test]
    #[should_panic(expected = "exceed")]
    fn gemm_rejects_out_of_bounds_strides() {
        let a = [0.0f32; 4];
        let mut c = [0.0f32; 4];
        f32::gemm(2, 2, 2, 1.0, &a, 2, 1, &a, 3, 1, 0.0, &mut c, 2, 1);
    }
}
