//! Per-dimension data normaliser (docs/method.md, "Training"): `x_norm = (x - shift) / scale`.

use crate::error::{Error, Result};

/// Per-dimension affine normaliser stored as `normalizer.shift [D]`, `normalizer.scale [D]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    /// Per-dimension shift, `[D]`.
    pub shift: Vec<f32>,
    /// Per-dimension scale, `[D]`, each positive.
    pub scale: Vec<f32>,
}

impl Normalizer {
    /// The identity on `d` dimensions (shift 0, scale 1).
    pub fn identity(d: usize) -> Self {
        Self { shift: vec![0.0; d], scale: vec![1.0; d] }
    }

    /// The dimension D.
    pub fn dim(&self) -> usize {
        self.shift.len()
    }

    /// True when shift is 0 and scale is 1 everywhere.
    pub fn is_identity(&self) -> bool {
        self.shift.iter().all(|&s| s == 0.0) && self.scale.iter().all(|&s| s == 1.0)
    }

    /// `standard`: per-dimension mean and (population) standard deviation of `rows` (`[N, d]`
    /// row-major). A constant dimension gets scale 1, so it is shifted but never divided by 0.
    pub fn fit_standard(rows: &[f32], d: usize) -> Result<Self> {
        let n = check_rows(rows, d)?;
        let mut mean = vec![0f64; d];
        for row in rows.chunks_exact(d) {
            for (m, &x) in mean.iter_mut().zip(row) {
                *m += x as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut var = vec![0f64; d];
        for row in rows.chunks_exact(d) {
            for ((v, &m), &x) in var.iter_mut().zip(&mean).zip(row) {
                *v += (x as f64 - m).powi(2);
            }
        }
        let scale = var.iter().map(|v| positive_or_one((v / n as f64).sqrt())).collect();
        Ok(Self { shift: mean.iter().map(|&m| m as f32).collect(), scale })
    }

    /// `minmax`: maps each dimension's `[min, max]` over `rows` onto `[-1, 1]`
    /// (shift = midpoint, scale = half range; a constant dimension gets scale 1).
    pub fn fit_minmax(rows: &[f32], d: usize) -> Result<Self> {
        check_rows(rows, d)?;
        let mut lo = vec![f64::INFINITY; d];
        let mut hi = vec![f64::NEG_INFINITY; d];
        for row in rows.chunks_exact(d) {
            for j in 0..d {
                lo[j] = lo[j].min(row[j] as f64);
                hi[j] = hi[j].max(row[j] as f64);
            }
        }
        let shift = lo.iter().zip(&hi).map(|(l, h)| (0.5 * (l + h)) as f32).collect();
        let scale = lo.iter().zip(&hi).map(|(l, h)| positive_or_one(0.5 * (h - l))).collect();
        Ok(Self { shift, scale })
    }

    /// `x <- (x - shift) / scale`, in place.
    pub fn normalize_row(&self, x: &mut [f32]) {
        debug_assert_eq!(x.len(), self.dim());
        for ((v, &s), &c) in x.iter_mut().zip(&self.shift).zip(&self.scale) {
            *v = (*v - s) / c;
        }
    }

    /// `x <- x * scale + shift`, in place (undoes [`Self::normalize_row`]).
    pub fn denormalize_row(&self, x: &mut [f32]) {
        debug_assert_eq!(x.len(), self.dim());
        for ((v, &s), &c) in x.iter_mut().zip(&self.shift).zip(&self.scale) {
            *v = *v * c + s;
        }
    }

    /// f64 version of [`Self::normalize_row`].
    pub fn normalize_row_f64(&self, x: &mut [f64]) {
        debug_assert_eq!(x.len(), self.dim());
        for ((v, &s), &c) in x.iter_mut().zip(&self.shift).zip(&self.scale) {
            *v = (*v - s as f64) / c as f64;
        }
    }

    /// f64 version of [`Self::denormalize_row`].
    pub fn denormalize_row_f64(&self, x: &mut [f64]) {
        debug_assert_eq!(x.len(), self.dim());
        for ((v, &s), &c) in x.iter_mut().zip(&self.shift).zip(&self.scale) {
            *v = *v * c as f64 + s as f64;
        }
    }

    /// Normalise every row of `[N, D]` row-major data in place.
    pub fn normalize_rows(&self, rows: &mut [f32]) {
        let d = self.dim().max(1);
        rows.chunks_exact_mut(d).for_each(|r| self.normalize_row(r));
    }

    /// Undo the normalisation of every row of `[N, D]` row-major data in place.
    pub fn denormalize_rows(&self, rows: &mut [f32]) {
        let d = self.dim().max(1);
        rows.chunks_exact_mut(d).for_each(|r| self.denormalize_row(r));
    }
}

fn check_rows(rows: &[f32], d: usize) -> Result<usize> {
    if d == 0 || rows.is_empty() || rows.len() % d != 0 {
        return Err(Error::data(format!(
            "cannot fit a normaliser: {} values are not a non-empty [N, {d}] array",
            rows.len()
        )));
    }
    if let Some(i) = rows.iter().position(|x| !x.is_finite()) {
        return Err(Error::data(format!(
            "cannot fit a normaliser: non-finite value {} at row {}, column {}",
            rows[i],
            i / d,
            i % d
        )));
    }
    Ok(rows.len() / d)
}

fn positive_or_one(s: f64) -> f32 {
    let s = s as f32;
    if s > 0.0 && s.is_finite() {
        s
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalize_then_denormalize_is_identity() {
        let n = Normalizer { shift: vec![1.5, -2.0, 0.25], scale: vec![0.5, 3.0, 1.25] };
        let x = [0.3f32, 7.0, -1.0];
        let mut y = x;
        n.normalize_row(&mut y);
        assert!((y[0] - (0.3 - 1.5) / 0.5).abs() < 1e-6);
        n.denormalize_row(&mut y);
        for (a, b) in x.iter().zip(&y) {
            assert!((a - b).abs() <= 1e-6 * a.abs().max(1.0));
        }
        let mut z = [0.3f64, 7.0, -1.0];
        n.normalize_row_f64(&mut z);
        n.denormalize_row_f64(&mut z);
        assert!((z[1] - 7.0).abs() < 1e-12);
    }

    #[test]
    fn fitted_normalisers_map_data_as_documented() {
        let rows = [1.0f32, 5.0, 3.0, 5.0, 2.0, 5.0];
        let s = Normalizer::fit_standard(&rows, 2).unwrap();
        assert!((s.shift[0] - 2.0).abs() < 1e-6);
        assert!((s.scale[0] - (2.0f32 / 3.0).sqrt()).abs() < 1e-6);
        assert_eq!(s.scale[1], 1.0, "constant dimension gets scale 1");
        let m = Normalizer::fit_minmax(&rows, 2).unwrap();
        let mut r = [3.0f32, 5.0];
        m.normalize_row(&mut r);
        assert_eq!(r, [1.0, 0.0]);
        let mut r = [1.0f32, 5.0];
        m.normalize_row(&mut r);
        assert_eq!(r[0], -1.0);
        assert!(Normalizer::fit_minmax(&[1.0, f32::NAN], 2).is_err());
        assert!(Normalizer::fit_standard(&[], 2).is_err());
    }
}
