//! Vector-Jacobian products of the layers (docs/formats.md, "Model files") for the CPU reference engine
//! (docs/architecture.md, "Engines"): Linear, LayerNorm, silu and gelu (the per-row time path is `layers::Time::rows`). Input
//! gradients are written or added (`accumulate`), weight gradients are always added into a same-shaped layer
//! (`Grads` mirror). `dW = dY^T X` and `dX = dY W` are single strided GEMMs.

use super::layers::{LayerNorm, Linear};
use super::scalar::Scalar;

impl<F: Scalar> Linear<F> {
    /// `dx [rows, inp] (=, or += with accumulate) dy [rows, out] W`.
    pub fn backward_input(&self, dy: &[F], rows: usize, dx: &mut [F], accumulate: bool) {
        let (i, o) = (self.inp, self.out);
        let beta = if accumulate { F::one() } else { F::zero() };
        F::gemm(
            rows,
            o,
            i,
            F::one(),
            &dy[..rows * o],
            o,
            1,
            &self.weight,
            i,
            1,
            beta,
            &mut dx[..rows * i],
            i,
            1,
        );
    }

    /// On a gradient mirror: `weight += dy^T x`, `bias += sum over rows of dy`, for the forward
    /// `y [rows, out] = x [rows, inp] W^T + b`.
    pub fn accumulate_grad(&mut self, x: &[F], dy: &[F], rows: usize) {
        let (i, o) = (self.inp, self.out);
        F::gemm(
            o,
            rows,
            i,
            F::one(),
            &dy[..rows * o],
            1,
            o,
            &x[..rows * i],
            i,
            1,
            F::one(),
            &mut self.weight,
            i,
            1,
        );
        for dr in dy[..rows * o].chunks_exact(o) {
            for (b, &d) in self.bias.iter_mut().zip(dr) {
                *b = *b + d;
            }
        }
    }
}

impl<F: Scalar> LayerNorm<F> {
    /// Backward of one row of `y = (x - mean) rstd weight + shift` (any per-row shift: its gradient
    /// is `dy` itself): `dx += rstd (g dy - mean(g dy) - xhat mean(g dy xhat))`, and on a gradient
    /// mirror `weight += dy xhat`, `bias += dy`.
    #[inline]
    pub fn backward_row(&self, x: &[F], dy: &[F], dx: &mut [F], grad: Option<&mut LayerNorm<F>>) {
        let (mean, rstd) = Self::stats(x);
        let n = F::from_f64(x.len() as f64);
        let (mut s1, mut s2) = (F::zero(), F::zero());
        match grad {
            Some(g) => {
                for ((((&xv, &d), &gm), gw), gb) in
                    x.iter().zip(dy).zip(&self.weight).zip(g.weight.iter_mut()).zip(g.bias.iter_mut())
                {
                    let xh = (xv - mean) * rstd;
                    let gd = gm * d;
                    s1 = s1 + gd;
                    s2 = s2 + gd * xh;
                    *gw = *gw + d * xh;
                    *gb = *gb + d;
                }
            }
            None => {
                for ((&xv, &d), &gm) in x.iter().zip(dy).zip(&self.weight) {
                    let gd = gm * d;
                    s1 = s1 + gd;
                    s2 = s2 + gd * (xv - mean) * rstd;
                }
            }
        }
        let (m1, m2) = (s1 / n, s2 / n);
        for (((o, &xv), &d), &gm) in dx.iter_mut().zip(x).zip(dy).zip(&self.weight) {
            let xh = (xv - mean) * rstd;
            *o = *o + rstd * (gm * d - m1 - xh * m2);
        }
    }

    /// [`LayerNorm::backward_row`] over `rows` rows of `x`, adding into `dx`.
    pub fn backward(
        &self,
        x: &[F],
        rows: usize,
        dy: &[F],
        dx: &mut [F],
        mut grad: Option<&mut LayerNorm<F>>,
    ) {
        let d = self.weight.len();
        for ((xr, dyr), dxr) in x[..rows * d]
            .chunks_exact(d)
            .zip(dy[..rows * d].chunks_exact(d))
            .zip(dx[..rows * d].chunks_exact_mut(d))
        {
            self.backward_row(xr, dyr, dxr, grad.as_deref_mut());
        }
    }
}

/// `d/dx [x s(u(x))] = s + x s (1 - s) du/dx`, `s = 1 / (1 + e^-u)`, from `t = e^-|u|` (never
/// overflows): `s (1 - s) = t / (1 + t)^2` without cancellation where s is near 0 or 1.
#[inline(always)]
fn sigmoid_gate_grad<F: Scalar>(x: F, u: F, du: F) -> F {
    let t = (-u.abs()).act_exp();
    let r = F::one() / (F::one() + t);
    let s = if u >= F::zero() { r } else { t * r };
    s + x * du * (t * r * r)
}

/// `silu'(z) = s (1 + z (1 - s))`, `s = 1 / (1 + e^-z)`.
#[inline]
pub fn silu_grad<F: Scalar>(z: F) -> F {
    sigmoid_gate_grad(z, z, F::one())
}

/// Derivative of [`super::layers::gelu`] as implemented, `x s(u)` with `u = c2 (x + k x^3)`:
/// `s + x s (1 - s) c2 (1 + 3 k x^2)` (equal to the tanh form's derivative).
#[inline]
pub fn gelu_grad<F: Scalar>(z: F) -> F {
    let c2 = F::from_f64(2.0 * (2.0 / std::f64::consts::PI).sqrt());
    let k = F::from_f64(0.044715);
    let three = F::from_f64(3.0);
    sigmoid_gate_grad(z, c2 * (z + k * z * z * z), c2 * (F::one() + three * k * z * z))
}

/// `d *= silu'(z)` elementwise (the backward of `a = silu(z)`, given `d = dL/da`).
pub fn silu_backward<F: Scalar>(z: &[F], d: &mut [F]) {
    for (dv, &zv) in d.iter_mut().zip(z) {
        *dv = *dv * silu_grad(zv);
    }
}

/// `d *= gelu'(z)` elementwise.
pub fn gelu_backward<F: Scalar>(z: &[F], d: &mut [F]) {
    for (dv, &zv) in d.iter_mut().zip(z) {
        *dv = *dv * gelu_grad(zv);
    }
}

#[cfg(test)]
pub(crate) mod fd {
    //! Central finite differences in f64 for the gradient checks.

    /// Gradient checks: `max|analytic - numeric| / max|numeric|` per tensor (absolute below
    /// `FD_FLOOR`) must stay under this.
    pub const FD_REL_TOL: f64 = 1e-6;
    /// Central difference step.
    pub const FD_STEP: f64 = 1e-6;
    /// Denominator floor of the relative error (tensors whose gradient is zero).
    pub const FD_FLOOR: f64 = 1e-2;

    /// `(f(v + h e_i) - f(v - h e_i)) / 2h` for each `i` in `idx`, restoring `v`.
    pub fn central(v: &mut [f64], idx: &[usize], mut f: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
        idx.iter()
            .map(|&i| {
                let x0 = v[i];
                v[i] = x0 + FD_STEP;
                let up = f(v);
                v[i] = x0 - FD_STEP;
                let dn = f(v);
                v[i] = x0;
                (up - dn) / (2.0 * FD_STEP)
            })
            .collect()
    }

    /// Relative error of `got` against the finite differences `want`.
    pub fn rel(got: &[f64], want: &[f64]) -> f64 {
        assert_eq!(got.len(), want.len());
        assert!(got.iter().chain(want).all(|v| v.is_finite()), "non-finite gradient");
        let num = got.iter().zip(want).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        let den = want.iter().fold(0.0f64, |m, b| m.max(b.abs())).max(FD_FLOOR);
        num / den
    }

    /// Every index of a tensor of `n` elements when small, else a spread-out subset of `k`.
    pub fn pick(n: usize, k: usize, salt: u64) -> Vec<usize> {
        if n <= k {
            return (0..n).collect();
        }
        let mut v: Vec<usize> = (0..k as u64)
            .map(|i| {
                ((i.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(salt * 0x632b_e59b)) >> 11) as usize % n
            })
            .collect();
        v.push(0);
        v.push(n - 1);
        v.sort_unstable();
        v.dedup();
        v
    }

    /// `sum(w * y)`.
    pub fn wsum(w: &[f64], y: &[f64]) -> f64 {
        w.iter().zip(y).map(|(a, b)| a * b).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::fd::*;
    use super::*;
    use crate::nn::call::Slots;
    use crate::nn::cpu_ops::{CpuBuf, CpuIo, CpuOps};
    use crate::nn::layers::{gelu, silu, TimeEmbed};
    use crate::nn::ops::{Slot, Tensor};
    use crate::nn::reference::randn;

    fn lin(inp: usize, out: usize, seed: u64) -> Linear<f64> {
        Linear { weight: randn(seed, 1, out * inp), bias: randn(seed, 2, out), inp, out, reduced: None }
    }

    #[test]
    fn linear_grads_match_finite_differences() {
        let (rows, inp, out) = (5, 7, 4);
        let l = lin(inp, out, 1);
        let mut x = randn(1, 3, rows * inp);
        let w = randn(1, 4, rows * out);
        let loss = |l: &Linear<f64>, x: &[f64]| {
            let mut y = vec![0.0; rows * out];
            l.forward(x, rows, &mut y);
            wsum(&w, &y)
        };
        let mut dx = vec![0.0; rows * inp];
        l.backward_input(&w, rows, &mut dx, false);
        let mut g = Linear { weight: vec![0.0; out * inp], bias: vec![0.0; out], inp, out, reduced: None };
        g.accumulate_grad(&x, &w, rows);
        let all = |n| (0..n).collect::<Vec<_>>();
        let l0 = l.clone();
        assert!(rel(&dx, &central(&mut x, &all(rows * inp), |x| loss(&l0, x))) < FD_REL_TOL);
        let xs = x.clone();
        let mut wt = l0.weight.clone();
        let num = central(&mut wt, &all(out * inp), |wt| {
            loss(&Linear { weight: wt.to_vec(), bias: l0.bias.clone(), inp, out, reduced: None }, &xs)
        });
        assert!(rel(&g.weight, &num) < FD_REL_TOL);
        let mut b = l0.bias.clone();
        let num = central(&mut b, &all(out), |b| {
            loss(&Linear { weight: l0.weight.clone(), bias: b.to_vec(), inp, out, reduced: None }, &xs)
        });
        assert!(rel(&g.bias, &num) < FD_REL_TOL);
        // accumulate adds: dx twice is 2 dx
        let mut dx2 = dx.clone();
        l0.backward_input(&w, rows, &mut dx2, true);
        assert!(dx2.iter().zip(&dx).all(|(a, b)| (a - 2.0 * b).abs() < 1e-12));
    }

    #[test]
    fn layer_norm_grads_match_finite_differences() {
        let (rows, d) = (4, 9);
        let ln = LayerNorm {
            weight: randn(2, 1, d).iter().map(|v| 1.0 + 0.3 * v).collect(),
            bias: randn(2, 2, d),
        };
        let mut x: Vec<f64> = randn(2, 3, rows * d).iter().map(|v| 2.0 * v + 0.5).collect();
        let w = randn(2, 4, rows * d);
        let loss = |ln: &LayerNorm<f64>, x: &[f64]| {
            let mut y = vec![0.0; rows * d];
            ln.forward(x, rows, &mut y);
            wsum(&w, &y)
        };
        let mut g = LayerNorm { weight: vec![0.0; d], bias: vec![0.0; d] };
        let mut dx = vec![0.5; rows * d];
        ln.backward(&x, rows, &w, &mut dx, Some(&mut g));
        dx.iter_mut().for_each(|v| *v -= 0.5);
        let all: Vec<usize> = (0..rows * d).collect();
        assert!(rel(&dx, &central(&mut x, &all, |x| loss(&ln, x))) < FD_REL_TOL);
        let xs = x.clone();
        let mut gw = ln.weight.clone();
        let num = central(&mut gw, &all[..d], |gw| {
            loss(&LayerNorm { weight: gw.to_vec(), bias: ln.bias.clone() }, &xs)
        });
        assert!(rel(&g.weight, &num) < FD_REL_TOL);
        let mut gb = ln.bias.clone();
        let num = central(&mut gb, &all[..d], |gb| {
            loss(&LayerNorm { weight: ln.weight.clone(), bias: gb.to_vec() }, &xs)
        });
        assert!(rel(&g.bias, &num) < FD_REL_TOL);
        // no-grad path gives the same dx
        let mut dx2 = vec![0.0; rows * d];
        ln.backward(&x, rows, &w, &mut dx2, None);
        assert!(rel(&dx2, &dx) < 1e-14);
    }

    #[test]
    fn activation_grads_match_finite_differences() {
        let mut z: Vec<f64> = randn(3, 1, 64).iter().map(|v| 3.0 * v).collect();
        z.extend([0.0, -30.0, 30.0, 1e-3]);
        for (name, f, g) in [
            ("silu", silu::<f64> as fn(f64) -> f64, silu_grad::<f64> as fn(f64) -> f64),
            ("gelu", gelu::<f64>, gelu_grad::<f64>),
        ] {
            let want: Vec<f64> =
                z.iter().map(|&v| (f(v + FD_STEP) - f(v - FD_STEP)) / (2.0 * FD_STEP)).collect();
            let got: Vec<f64> = z.iter().map(|&v| g(v)).collect();
            assert!(rel(&got, &want) < FD_REL_TOL, "{name}");
            // f32 agrees with f64
            let g32: Vec<f64> = z
                .iter()
                .map(|&v| if name == "silu" { silu_grad(v as f32) } else { gelu_grad(v as f32) } as f64)
                .collect();
            assert!(rel(&g32, &got) < 1e-6, "{name} f32");
            let mut d = vec![1.0; z.len()];
            if name == "silu" {
                silu_backward(&z, &mut d)
            } else {
                gelu_backward(&z, &mut d)
            }
            assert_eq!(d, got);
        }
    }

    #[test]
    fn time_path_grads_match_finite_differences() {
        let (e, h) = (10, 6);
        let te = TimeEmbed { l1: lin(e, h, 4), l2: lin(h, h, 5) };
        let ts = [1usize, 17, 500, 999, 17];
        let w = randn(4, 9, ts.len() * h);
        // the time path over the op interface: temb into its slot, then the weight gradients
        let n = ts.len();
        let temb_rows = |te: &TimeEmbed<f64>, slots: &mut Slots<f64>| {
            let mut o = CpuOps::new(slots, CpuIo::default(), None, None, 0);
            te.rows(&mut o, &ts[..], n).unwrap();
            slots.bufs[Slot::Temb.index()][..n * h].to_vec()
        };
        let mut slots = Slots::default();
        let temb = temb_rows(&te, &mut slots);
        for (r, &t) in ts.iter().enumerate() {
            let one = te.temb(t);
            assert!(rel(&temb[r * h..(r + 1) * h], &one) < 1e-14, "row {r}");
        }
        let mut g = TimeEmbed { l1: lin(e, h, 4), l2: lin(h, h, 5) };
        for v in [&mut g.l1.weight, &mut g.l1.bias, &mut g.l2.weight, &mut g.l2.bias] {
            v.fill(0.0);
        }
        let io = CpuIo { d_out: &w, ..Default::default() };
        let mut o = CpuOps::new(&mut slots, io, None, None, 0);
        te.rows_backward(&mut o, &Tensor::new(CpuBuf::DOut, n, h), &mut g).unwrap();
        let loss = |te: &TimeEmbed<f64>| wsum(&w, &temb_rows(te, &mut Slots::default()));
        let mut probe = te.clone();
        for (which, got) in [(0, &g.l1.weight), (1, &g.l1.bias), (2, &g.l2.weight), (3, &g.l2.bias)] {
            let mut v = [&te.l1.weight, &te.l1.bias, &te.l2.weight, &te.l2.bias][which].clone();
            let idx: Vec<usize> = (0..v.len()).collect();
            let num = central(&mut v, &idx, |v| {
                let t = [&mut probe.l1.weight, &mut probe.l1.bias, &mut probe.l2.weight, &mut probe.l2.bias];
                t.into_iter().nth(which).unwrap().copy_from_slice(v);
                loss(&probe)
            });
            probe = te.clone();
            assert!(rel(got, &num) < FD_REL_TOL, "tensor {which}");
        }
    }
}
