//! From actions to integers and back: the DCT (scipy's, bit for bit), scaling and rounding
//! as numpy rounds, and the code points of a chunk's text.

use crate::error::{CodecError, Result};

/// The orthonormal DCT of length `n`.
///
/// Forward: scipy's own algorithm (pocketfft's FFT-based DCT-II, reproduced operation for
/// operation in [`crate::dct`]), so the coefficients are scipy's to the last bit and
/// round-half-to-even decides exact ties (common: a 0/1 gripper at T = 16 puts coefficients on
/// half-integers) as the reference does. For the lengths where pocketfft switches to Bluestein's
/// algorithm (191, 199, 211, …: prime factors above ~50) a plain f64 cosine sum stands in; it
/// agrees with scipy except possibly on exact ties. Inverse: the same cosine matrix.
pub(super) struct Dct {
    n: usize,
    cos: Vec<f64>,
    /// √(2/n), scipy's orthonormal factor for every k (X₀ additionally gets √2·½).
    ortho: f64,
    exact: Option<crate::dct::Dct2>,
}

impl Dct {
    pub(super) fn new(n: usize) -> Self {
        let mut cos = vec![0.0; n * n];
        let period = 4 * n;
        for k in 0..n {
            for i in 0..n {
                // Reducing the integer angle first keeps every cosine argument in [0, 2π).
                let a = (k * (2 * i + 1)) % period;
                cos[k * n + i] = (std::f64::consts::PI * a as f64 / (2 * n) as f64).cos();
            }
        }
        Self {
            n,
            cos,
            ortho: (2.0 / n as f64).sqrt(),
            exact: crate::dct::Dct2::new(n),
        }
    }

    /// `out (T, D) = DCT-II of x (T, D)` along T.
    pub(super) fn forward(&self, x: &[f64], d: usize, out: &mut [f64]) {
        if let Some(exact) = &self.exact {
            exact.forward(x, d, out);
            return;
        }
        // scipy's scaling order: √(2/n) after the sum, X₀ once more by √2·½.
        out.fill(0.0);
        for k in 0..self.n {
            let row = &mut out[k * d..(k + 1) * d];
            for i in 0..self.n {
                let c = self.cos[k * self.n + i];
                for (o, &v) in row.iter_mut().zip(&x[i * d..(i + 1) * d]) {
                    *o += c * v;
                }
            }
        }
        for o in out.iter_mut() {
            *o *= self.ortho;
        }
        for o in &mut out[..d] {
            *o *= std::f64::consts::SQRT_2 * 0.5;
        }
    }

    /// `out (T, D) = DCT-III (the inverse) of c (T, D)` along T, one column at a time. Quantised
    /// chunks are mostly zero coefficients, so only the non-zero ones are spread over time.
    pub(super) fn inverse(&self, c: &[f64], d: usize, out: &mut [f64]) {
        let n = self.n;
        // cos(πk(2(n−1−i)+1)/2n) = (−1)^k cos(πk(2i+1)/2n): the even and the odd k summed
        // over the first half of the times give both halves.
        let h = n.div_ceil(2);
        let s0 = (1.0 / n as f64).sqrt();
        let mut even = vec![0.0; h];
        let mut odd = vec![0.0; h];
        // Most quantised coefficients are zero, in no fixed pattern: the non-zero ones of a
        // column are gathered without a branch per coefficient, then spread over time.
        let mut terms = vec![(0, 0.0); n + 1];
        for j in 0..d {
            let mut gather = |from: usize, at: usize| {
                let mut end = at;
                for k in (from..n).step_by(2) {
                    let v = c[k * d + j] * if k == 0 { s0 } else { self.ortho };
                    terms[end] = (k, v);
                    end += usize::from(v != 0.0);
                }
                end
            };
            let (ne, no) = (gather(0, 0), gather(1, h));
            for (sum, terms) in [(&mut even, &terms[..ne]), (&mut odd, &terms[h..no])] {
                sum.fill(0.0);
                // Four terms per pass over the sum, added in the same order as one by one:
                // a quarter of the loads and stores of the sum.
                let mut quads = terms.chunks_exact(4);
                for q in &mut quads {
                    let row = |t: usize| &self.cos[q[t].0 * n..q[t].0 * n + h];
                    let (b0, b1, b2, b3) = (row(0), row(1), row(2), row(3));
                    let (v0, v1, v2, v3) = (q[0].1, q[1].1, q[2].1, q[3].1);
                    let rows = b0.iter().zip(b1).zip(b2).zip(b3);
                    for (o, (((&c0, &c1), &c2), &c3)) in sum.iter_mut().zip(rows) {
                        *o = *o + c0 * v0 + c1 * v1 + c2 * v2 + c3 * v3;
                    }
                }
                for &(k, v) in quads.remainder() {
                    for (o, &b) in sum.iter_mut().zip(&self.cos[k * n..k * n + h]) {
                        *o += b * v;
                    }
                }
            }
            for i in 0..h {
                out[i * d + j] = even[i] + odd[i];
                out[(n - 1 - i) * d + j] = even[i] - odd[i];
            }
            if n % 2 == 1 {
                // The middle time is its own mirror, where every odd cosine is zero.
                out[(h - 1) * d + j] = even[h - 1];
            }
        }
    }
}

pub(super) fn check_scale(scale: f64) -> Result<()> {
    if scale.is_finite() && scale > 0.0 {
        Ok(())
    } else {
        Err(CodecError::Value {
            arg: "scale",
            message: format!("must be positive and finite, got {scale}"),
        })
    }
}

/// numpy's `around`: to the nearest integer, ties to even. `f64::round_ties_even` is a libm
/// call on baseline x86-64 (no SSE4.1 `roundsd`), ten times slower than this: below 2⁵² adding
/// and removing 2⁵² rounds in the FPU's default mode, which is ties-to-even; above it every
/// f64 is already an integer. NaN stays NaN.
pub(super) fn round_half_even(v: f64) -> f64 {
    const BIG: f64 = 4_503_599_627_370_496.0; // 2^52
    let a = v.abs();
    if a < BIG {
        ((a + BIG) - BIG).copysign(v)
    } else {
        v
    }
}

/// Rounded scaled DCT coefficients (T·D) of one chunk, checking every value first.
pub(super) fn quantised(
    dct: &Dct,
    x: &[f64],
    chunk: usize,
    d: usize,
    scale: f64,
) -> Result<Vec<i64>> {
    if let Some(j) = crate::first_non_finite(x) {
        return Err(CodecError::Value {
            arg: "chunks",
            message: format!(
                "chunk {chunk}, element ({}, {}) is {}; every value must be finite",
                j / d,
                j % d,
                x[j]
            ),
        });
    }
    let mut c = vec![0.0; x.len()];
    dct.forward(x, d, &mut c);
    let rounded: Vec<f64> = c.iter().map(|&v| round_half_even(v * scale)).collect();
    // NaN too: huge finite inputs can overflow inside the FFT to inf − inf.
    // ±2^53: exact in f64 and in i64, and far beyond any code point.
    if let Some(j) = rounded
        .iter()
        .position(|r| r.is_nan() || r.abs() > 9_007_199_254_740_992.0)
    {
        return Err(CodecError::Value {
            arg: "chunks",
            message: format!(
                "chunk {chunk}: DCT coefficient ({}, {}) times scale is {}, too large to \
                 tokenize; are the actions normalised?",
                j / d,
                j % d,
                rounded[j]
            ),
        });
    }
    Ok(rounded.iter().map(|&r| r as i64).collect())
}

/// The code points of the reference's text of one chunk: `max(v − min_token, 0)`. On failure
/// the flat index and value of the first coefficient that is no Unicode scalar.
pub(super) fn code_points(
    coeffs: &[i64],
    min_token: i64,
) -> std::result::Result<Vec<u32>, (usize, i64)> {
    coeffs
        .iter()
        .enumerate()
        .map(|(j, &v)| {
            let cp = v.saturating_sub(min_token).max(0);
            u32::try_from(cp)
                .ok()
                .filter(|&c| char::from_u32(c).is_some())
                .ok_or((j, v))
        })
        .collect()
}

pub(super) fn bad_code_point(chunk: usize, j: usize, d: usize, v: i64) -> CodecError {
    CodecError::Value {
        arg: "chunks",
        message: format!(
            "chunk {chunk}: rounded coefficient ({}, {}) = {v} lies far outside the fitted range \
             (its character would not be a Unicode scalar); clip or renormalise the actions",
            j / d,
            j % d
        ),
    }
}
