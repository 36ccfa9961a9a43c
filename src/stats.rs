//! Special functions for the prior's rules and report (docs/method.md, "The prior"): the normal CDF and quantile,
//! the regularised incomplete gamma function and the chi-square quantile (exact and Wilson–Hilferty);
//! and for `dmc bench`'s seed intervals: the regularised incomplete beta function, Student's t
//! CDF and quantile, and the t interval of a sample's mean.

/// Standard normal CDF `Phi(x)`.
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * libm::erfc(-x / std::f64::consts::SQRT_2)
}

/// Standard normal quantile `Phi^{-1}(p)`, p in (0,1): Acklam's rational start refined by Halley steps.
#[allow(clippy::excessive_precision)]
pub fn normal_quantile(p: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "normal quantile needs p in (0,1)");
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383577518672690e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [7.784695709041462e-3, 3.224671290700398e-1, 2.445134137142996, 3.754408661907416];
    let pl = 0.02425;
    let mut x = if p < pl {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - pl {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        let q = (-2.0 * (1.0 - p).ln()).sqrt();
        -(((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    for _ in 0..2 {
        let e = normal_cdf(x) - p;
        let u = e * (2.0 * std::f64::consts::PI).sqrt() * (x * x / 2.0).exp();
        x -= u / (1.0 + x * u / 2.0);
    }
    x
}

/// The regularised lower incomplete gamma function `P(a, x)`, a > 0, x >= 0.
pub fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let ln_pre = a * x.ln() - x - libm::lgamma(a);
    if x < a + 1.0 {
        // series: P = e^{-x} x^a / Gamma(a+1) * sum x^n / ((a+1)...(a+n))
        let (mut ap, mut term, mut sum) = (a, 1.0 / a, 1.0 / a);
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum.ln() + ln_pre).exp().min(1.0)
    } else {
        // continued fraction for Q (modified Lentz)
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-16 {
                break;
            }
        }
        (1.0 - (ln_pre.exp() * h)).max(0.0)
    }
}

/// Chi-square CDF with `k` degrees of freedom.
pub fn chi2_cdf(k: f64, x: f64) -> f64 {
    gamma_p(k / 2.0, x / 2.0)
}

/// The exact chi-square quantile `chi2_{k,c}` (inverse regularised gamma), c in (0,1).
pub fn chi2_quantile(k: usize, c: f64) -> f64 {
    assert!(k >= 1 && c > 0.0 && c < 1.0);
    let kf = k as f64;
    let (mut lo, mut hi) = (0.0, chi2_quantile_wh(k, c).max(1e-3) * 2.0 + 10.0);
    while chi2_cdf(kf, hi) < c {
        hi *= 2.0;
    }
    let mut x = chi2_quantile_wh(k, c).clamp(lo + 1e-12, hi);
    // Newton on the CDF with a bisection bracket as safeguard.
    for _ in 0..200 {
        let f = chi2_cdf(kf, x) - c;
        if f.abs() < 1e-15 {
            break;
        }
        if f < 0.0 {
            lo = x;
        } else {
            hi = x;
        }
        let pdf = ((kf / 2.0 - 1.0) * x.ln()
            - x / 2.0
            - (kf / 2.0) * std::f64::consts::LN_2
            - libm::lgamma(kf / 2.0))
        .exp();
        let mut nx = x - f / pdf;
        if !(nx > lo && nx < hi && nx.is_finite()) {
            nx = 0.5 * (lo + hi);
        }
        if (nx - x).abs() < 1e-14 * x.max(1.0) {
            x = nx;
            break;
        }
        x = nx;
    }
    x
}

/// Wilson–Hilferty's chi-square quantile `k (1 - 2/(9k) + z sqrt(2/(9k)))^3`, z = Phi^{-1}(c).
pub fn chi2_quantile_wh(k: usize, c: f64) -> f64 {
    let kf = k as f64;
    let z = normal_quantile(c);
    let h = 2.0 / (9.0 * kf);
    (kf * (1.0 - h + z * h.sqrt()).powi(3)).max(0.0)
}

/// The regularised incomplete beta function `I_x(a, b)`, a, b > 0, x in [0, 1]: the continued
/// fraction of Numerical Recipes (modified Lentz), on the side of `x` where it converges fast.
pub fn beta_inc(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = libm::lgamma(a + b) - libm::lgamma(a) - libm::lgamma(b) + a * x.ln() + b * (1.0 - x).ln();
    if x < (a + 1.0) / (a + b + 2.0) {
        ln_front.exp() * beta_fraction(a, b, x) / a
    } else {
        1.0 - ln_front.exp() * beta_fraction(b, a, 1.0 - x) / b
    }
}

/// The continued fraction of [`beta_inc`].
fn beta_fraction(a: f64, b: f64, x: f64) -> f64 {
    let tiny = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < tiny {
        d = tiny;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..10_000 {
        let m = m as f64;
        let m2 = 2.0 * m;
        let even = m * (b - m) * x / ((qam + m2) * (a + m2));
        let odd = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        for (j, aa) in [even, odd].into_iter().enumerate() {
            d = 1.0 + aa * d;
            if d.abs() < tiny {
                d = tiny;
            }
            c = 1.0 + aa / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            h *= d * c;
            if j == 1 && (d * c - 1.0).abs() < 1e-16 {
                return h;
            }
        }
    }
    h
}

/// Student's t CDF with `nu` > 0 degrees of freedom:
/// `1 - I_{nu / (nu + t^2)}(nu / 2, 1 / 2) / 2` for t >= 0, by symmetry below.
pub fn student_t_cdf(nu: f64, t: f64) -> f64 {
    if t.is_nan() {
        return f64::NAN;
    }
    let tail = 0.5 * beta_inc(nu / 2.0, 0.5, nu / (nu + t * t));
    if t >= 0.0 {
        1.0 - tail
    } else {
        tail
    }
}

/// Student's t quantile `t_{p, nu}`, p in (0, 1), nu > 0: the CDF inverted by bisection on a
/// doubling bracket (to the last bits; the CDF is monotone, so this cannot miss).
pub fn student_t_quantile(nu: f64, p: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0 && nu > 0.0, "the t quantile needs p in (0,1) and nu > 0");
    if p < 0.5 {
        return -student_t_quantile(nu, 1.0 - p);
    }
    if p == 0.5 {
        return 0.0;
    }
    let mut hi = 1.0;
    while student_t_cdf(nu, hi) < p {
        hi *= 2.0;
        if !hi.is_finite() {
            return f64::INFINITY;
        }
    }
    let mut lo = 0.0;
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if student_t_cdf(nu, mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// A sample's mean with its two-sided 95% t interval: `half_width` is
/// `t_{0.975, n-1} s / sqrt(n)` (s the sample standard deviation), `None` for one value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeanInterval {
    /// The sample mean.
    pub mean: f64,
    /// The interval's half width (`None` for one value).
    pub half_width: Option<f64>,
    /// The number of values.
    pub n: usize,
}

/// The mean and 95% t interval of `values` (empty: `None`).
pub fn t_interval(values: &[f64]) -> Option<MeanInterval> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return Some(MeanInterval { mean, half_width: None, n });
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let t = student_t_quantile((n - 1) as f64, 0.975);
    Some(MeanInterval { mean, half_width: Some(t * (var / n as f64).sqrt()), n })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chi2_known_values() {
        assert!((chi2_quantile(2, 0.95) - 5.991464547107979).abs() < 1e-9);
        assert!((chi2_quantile(160, 0.95) - 190.5164).abs() < 1e-3);
        assert!((chi2_quantile(1, 0.95) - 3.841458820694124).abs() < 1e-9);
        assert!((chi2_quantile(10, 0.01) - 2.558212).abs() < 1e-5);
        // 2 dof: closed form -2 ln(1-c)
        for c in [0.1, 0.5, 0.9, 0.999] {
            assert!((chi2_quantile(2, c) + 2.0 * (1.0f64 - c).ln()).abs() < 1e-9);
        }
    }

    #[test]
    fn wilson_hilferty_within_known_error() {
        // W-H has relative error under ~1% for k >= 2 at usual confidences, shrinking with k.
        for (k, tol) in [(2usize, 0.02), (10, 0.003), (160, 2e-4)] {
            let (e, w) = (chi2_quantile(k, 0.95), chi2_quantile_wh(k, 0.95));
            assert!(((w - e) / e).abs() < tol, "k={k}: exact {e}, wh {w}");
        }
    }

    #[test]
    fn normal_functions() {
        assert!((normal_cdf(1.959963984540054) - 0.975).abs() < 1e-13);
        for p in [1e-10, 0.01, 0.3, 0.5, 0.975, 1.0 - 1e-9] {
            assert!((normal_cdf(normal_quantile(p)) - p).abs() < 1e-11 * p.clamp(1e-3, 1.0) + 1e-15);
        }
    }

    #[test]
    fn incomplete_beta_and_t_known_values() {
        // I_0.4(2, 3) = P(Binomial(4, 0.4) >= 2) = 0.5248
        assert!((beta_inc(2.0, 3.0, 0.4) - 0.5248).abs() < 1e-13);
        assert!((beta_inc(1.0, 1.0, 0.3) - 0.3).abs() < 1e-14);
        assert!((beta_inc(0.5, 0.5, 0.5) - 0.5).abs() < 1e-13);
        // Cauchy (nu = 1): F(t) = 1/2 + atan(t) / pi
        for t in [-3.0f64, -0.2, 0.7, 12.0] {
            assert!((student_t_cdf(1.0, t) - (0.5 + t.atan() / std::f64::consts::PI)).abs() < 1e-13, "{t}");
        }
        for (nu, want) in [
            (1.0, 12.706204736174707),
            (2.0, 4.302652729749464),
            (3.0, 3.182446305284263),
            (9.0, 2.262157162798205),
            (30.0, 2.042272456301238),
        ] {
            let q = student_t_quantile(nu, 0.975);
            assert!((q - want).abs() < 1e-9, "t_(0.975, {nu}) = {q}, want {want}");
        }
        // nu = 2 in closed form: t = (2p - 1) sqrt(2 / (4 p (1 - p)))
        for p in [0.6f64, 0.9, 0.995] {
            let want = (2.0 * p - 1.0) * (2.0 / (4.0 * p * (1.0 - p))).sqrt();
            assert!((student_t_quantile(2.0, p) - want).abs() < 1e-10, "{p}");
        }
        assert!((student_t_quantile(5.0, 0.025) + student_t_quantile(5.0, 0.975)).abs() < 1e-14);
        // large nu tends to the normal quantile
        assert!((student_t_quantile(1e7, 0.975) - 1.959963984540054).abs() < 1e-6);
    }

    #[test]
    fn t_interval_known_answers() {
        assert_eq!(t_interval(&[]), None);
        assert_eq!(t_interval(&[0.3]), Some(MeanInterval { mean: 0.3, half_width: None, n: 1 }));
        let c = t_interval(&[0.25; 4]).unwrap();
        assert_eq!((c.mean, c.half_width), (0.25, Some(0.0)));
        // two values 1 and 3: mean 2, s = sqrt(2), half width 12.7062 * sqrt(2) / sqrt(2)
        let two = t_interval(&[1.0, 3.0]).unwrap();
        assert_eq!(two.mean, 2.0);
        assert!((two.half_width.unwrap() - 12.706204736174707).abs() < 1e-9);
        // 1, 2, 6: mean 3, s^2 = (4 + 1 + 9) / 2 = 7, half width 4.302653 sqrt(7 / 3)
        let three = t_interval(&[1.0, 2.0, 6.0]).unwrap();
        assert_eq!((three.mean, three.n), (3.0, 3));
        assert!((three.half_width.unwrap() - 4.302652729749464 * (7.0f64 / 3.0).sqrt()).abs() < 1e-9);
    }
}
