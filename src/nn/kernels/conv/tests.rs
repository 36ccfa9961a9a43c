//! The convolutions against a direct formula and their gradients against finite differences.

use super::*;
use crate::nn::backward::fd::{central, rel, wsum, FD_REL_TOL};
use crate::nn::reference::randn;
use crate::testing::assert_close;

/// The shapes every test runs: diffusers' convolutions (k 5 pad 2, the 1x1 residual, the
/// downsampling k 3 s 2 p 1 on even and odd lengths, the upsampling transposed k 4 s 2 p 1)
/// and awkward ones (padding wider than the kernel reaches, stride 3, length 1).
fn shapes() -> Vec<ConvShape> {
    let c = ConvShape::conv;
    let t = ConvShape::transposed;
    vec![
        c(2, 3, 4, 8, 5, 1, 2),
        c(3, 5, 2, 7, 1, 1, 0),
        c(2, 4, 3, 8, 3, 2, 1),
        c(2, 3, 3, 7, 3, 2, 1),
        c(1, 2, 3, 5, 3, 3, 4),
        c(2, 3, 2, 1, 5, 1, 2),
        t(2, 4, 3, 4, 4, 2, 1),
        t(2, 3, 2, 5, 4, 2, 1),
        t(1, 2, 3, 3, 3, 3, 0),
        t(2, 2, 2, 1, 4, 2, 1),
        t(1, 3, 2, 4, 5, 1, 2),
    ]
}

/// Strided rows: each shape again with its rows `extra` elements apart (garbage between).
fn strided(s: ConvShape) -> ConvShape {
    s.with_ld(s.ldx + 3, s.ldy + 5)
}

/// The definitions of the module docs, one output element at a time.
fn naive(s: &ConvShape, x: &[f64], w: &[f64], b: &[f64]) -> Vec<f64> {
    let lout = s.lout();
    let (ci_n, co_n, kk, st, p) = (s.cin, s.cout, s.kernel, s.stride as i64, s.pad as i64);
    let mut y = vec![0.0; s.rows * s.ldy];
    for r in 0..s.rows {
        for co in 0..co_n {
            for j in 0..lout {
                y[r * s.ldy + co * lout + j] = b[co];
            }
        }
        for ci in 0..ci_n {
            for co in 0..co_n {
                for k in 0..kk {
                    if s.transposed {
                        for i in 0..s.lin {
                            let j = i as i64 * st + k as i64 - p;
                            if (0..lout as i64).contains(&j) {
                                y[r * s.ldy + co * lout + j as usize] +=
                                    w[(ci * co_n + co) * kk + k] * x[r * s.ldx + ci * s.lin + i];
                            }
                        }
                    } else {
                        for lo in 0..lout {
                            let l = lo as i64 * st + k as i64 - p;
                            if (0..s.lin as i64).contains(&l) {
                                y[r * s.ldy + co * lout + lo] +=
                                    w[(co * ci_n + ci) * kk + k] * x[r * s.ldx + ci * s.lin + l as usize];
                            }
                        }
                    }
                }
            }
        }
    }
    y
}

fn fwd(s: &ConvShape, x: &[f64], w: &[f64], b: Option<&[f64]>, y: &mut [f64], acc: bool) {
    if s.transposed {
        conv_transpose1d(s, x, w, b, y, acc)
    } else {
        conv1d(s, x, w, b, y, acc)
    }
}

/// Only the rows' `[C, L]` parts of a strided buffer.
fn valid(v: &[f64], rows: usize, ld: usize, n: usize) -> Vec<f64> {
    (0..rows).flat_map(|r| v[r * ld..r * ld + n].to_vec()).collect()
}

#[test]
fn forward_matches_the_direct_formula() {
    for (i, s0) in shapes().into_iter().enumerate() {
        for s in [s0, strided(s0)] {
            let seed = 10 + i as u64;
            let x = randn(seed, 1, s.rows * s.ldx);
            let w = randn(seed, 2, s.weights());
            let b = randn(seed, 3, s.cout);
            let n = s.cout * s.lout();
            let want = valid(&naive(&s, &x, &w, &b), s.rows, s.ldy, n);
            let mut y = vec![f64::NAN; s.rows * s.ldy];
            fwd(&s, &x, &w, Some(&b), &mut y, false);
            assert_close(&valid(&y, s.rows, s.ldy, n), &want, 1e-12, &format!("{s:?}"));
            // accumulate adds the convolution (with its bias, if given) to what is there
            let zero = vec![0.0; s.cout];
            let no_bias = valid(&naive(&s, &x, &w, &zero), s.rows, s.ldy, n);
            fwd(&s, &x, &w, None, &mut y, true);
            let twice: Vec<f64> = want.iter().zip(&no_bias).map(|(a, b)| a + b).collect();
            assert_close(&valid(&y, s.rows, s.ldy, n), &twice, 1e-12, &format!("{s:?} accumulate"));
            fwd(&s, &x, &w, Some(&b), &mut y, true);
            let thrice: Vec<f64> = twice.iter().zip(&want).map(|(a, b)| a + b).collect();
            assert_close(&valid(&y, s.rows, s.ldy, n), &thrice, 1e-12, &format!("{s:?} accumulate, bias"));
            // f32 against f64
            let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
            let mut y32 = vec![f32::NAN; s.rows * s.ldy];
            if s.transposed {
                conv_transpose1d(&s, &f(&x), &f(&w), Some(&f(&b)), &mut y32, false);
            } else {
                conv1d(&s, &f(&x), &f(&w), Some(&f(&b)), &mut y32, false);
            }
            let got: Vec<f64> = valid(&y32.iter().map(|&v| v as f64).collect::<Vec<_>>(), s.rows, s.ldy, n);
            assert_close(&got, &want, 1e-5, &format!("{s:?} f32"));
        }
    }
}

#[test]
fn lengths_follow_pytorch() {
    // diffusers' Downsample1D (k 3, s 2, p 1) halves even lengths and rounds odd ones up;
    // its Upsample1D (transposed k 4, s 2, p 1) doubles
    assert_eq!(ConvShape::conv(1, 1, 1, 16, 3, 2, 1).lout(), 8);
    assert_eq!(ConvShape::conv(1, 1, 1, 7, 3, 2, 1).lout(), 4);
    assert_eq!(ConvShape::conv(1, 1, 1, 16, 5, 1, 2).lout(), 16);
    assert_eq!(ConvShape::transposed(1, 1, 1, 8, 4, 2, 1).lout(), 16);
    assert_eq!(ConvShape::transposed(1, 1, 1, 3, 3, 3, 0).lout(), 9);
}

/// `L = sum(c * y)`: dx, dw and db against central differences.
#[test]
fn backward_matches_finite_differences() {
    for (i, s0) in shapes().into_iter().enumerate() {
        for s in [s0, strided(s0)] {
            let seed = 40 + i as u64;
            let mut x = randn(seed, 1, s.rows * s.ldx);
            let mut w = randn(seed, 2, s.weights());
            let mut b = randn(seed, 3, s.cout);
            let c = randn(seed, 4, s.rows * s.ldy);
            let loss = |x: &[f64], w: &[f64], b: &[f64]| {
                let mut y = vec![0.0; s.rows * s.ldy];
                fwd(&s, x, w, Some(b), &mut y, false);
                wsum(&c, &y)
            };
            // dx, accumulated onto a known start
            let mut dx = vec![1.0; s.rows * s.ldx];
            let mut dw = vec![0.5; s.weights()];
            let mut db = vec![0.25; s.cout];
            if s.transposed {
                conv_transpose1d_backward_input(&s, &w, &c, &mut dx, true);
                conv_transpose1d_backward_weight(&s, &x, &c, &mut dw, Some(&mut db));
            } else {
                conv1d_backward_input(&s, &w, &c, &mut dx, true);
                conv1d_backward_weight(&s, &x, &c, &mut dw, Some(&mut db));
            }
            let xi: Vec<usize> = (0..s.rows)
                .flat_map(|r| (r * s.ldx..r * s.ldx + s.cin * s.lin).collect::<Vec<_>>())
                .collect();
            let (wc, bc) = (w.clone(), b.clone());
            let nx = central(&mut x, &xi, |x| loss(x, &wc, &bc));
            let gx: Vec<f64> = xi.iter().map(|&i| dx[i] - 1.0).collect();
            let e = rel(&gx, &nx);
            assert!(e < FD_REL_TOL, "{s:?} dx: {e}");
            let xc = x.clone();
            let all: Vec<usize> = (0..w.len()).collect();
            let nw = central(&mut w, &all, |w| loss(&xc, w, &bc));
            let gw: Vec<f64> = dw.iter().map(|v| v - 0.5).collect();
            let e = rel(&gw, &nw);
            assert!(e < FD_REL_TOL, "{s:?} dw: {e}");
            let wc = w.clone();
            let all: Vec<usize> = (0..b.len()).collect();
            let nb = central(&mut b, &all, |b| loss(&xc, &wc, b));
            let gb: Vec<f64> = db.iter().map(|v| v - 0.25).collect();
            let e = rel(&gb, &nb);
            assert!(e < FD_REL_TOL, "{s:?} db: {e}");
            // without accumulate dx is overwritten (the gaps between rows untouched)
            let mut dx2 = vec![f64::NAN; s.rows * s.ldx];
            if s.transposed {
                conv_transpose1d_backward_input(&s, &w, &c, &mut dx2, false);
            } else {
                conv1d_backward_input(&s, &w, &c, &mut dx2, false);
            }
            let got: Vec<f64> = xi.iter().map(|&i| dx2[i]).collect();
            assert_close(&got, &gx, 1e-12, &format!("{s:?} dx written"));
        }
    }
}

/// The transposed convolution is the convolution's input gradient (same weights, same
/// stride and padding), as the GPU kernels rely on.
#[test]
fn transposed_forward_is_the_input_gradient() {
    let s = ConvShape::conv(2, 3, 4, 9, 3, 2, 1);
    let t = ConvShape::transposed(2, 4, 3, s.lout(), 3, 2, 1);
    let w = randn(7, 1, s.weights());
    let dy = randn(7, 2, s.rows * s.ldy);
    let mut dx = vec![0.0; s.rows * s.ldx];
    conv1d_backward_input(&s, &w, &dy, &mut dx, false);
    // convT of Lin 5 gives (5 - 1) 2 - 2 + 3 = 9
    assert_eq!(t.lout(), s.lin);
    let mut y = vec![0.0; t.rows * t.ldy];
    conv_transpose1d(&t, &dy, &w, None, &mut y, false);
    assert_close(&y, &dx, 1e-12, "convT = conv'");
}
