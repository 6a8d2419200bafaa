//! Normalisation of unified vectors with [`NormStats`], and its inverse.

use crate::error::{CodecError, Result};
use crate::stats::NormStats;

/// How values are mapped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    /// `[min, max]` → `[−1, 1]`.
    MinMax,
    /// `[q01, q99]` → `[−1, 1]` (optionally clipped).
    Quantile,
    /// `(x − mean) / std`.
    MeanStd,
}

impl NormMode {
    /// Parses `"min_max"`, `"quantile"` or `"mean_std"`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "min_max" => Ok(Self::MinMax),
            "quantile" => Ok(Self::Quantile),
            "mean_std" => Ok(Self::MeanStd),
            _ => Err(CodecError::Value {
                arg: "mode",
                message: format!(
                    "unknown value {s:?}; expected 'min_max', 'quantile' or 'mean_std'"
                ),
            }),
        }
    }
}

/// Per dimension `y = (x − center) · gain`; `gain = 0` for zero-range or masked dims.
fn affine(stats: &NormStats, mode: NormMode, mask: Option<&[bool]>) -> Result<Vec<(f64, f64)>> {
    let d = stats.dim();
    if let Some(m) = mask {
        if m.len() != d {
            return Err(CodecError::Shape {
                arg: "mask",
                message: format!("expected {d} values, got {}", m.len()),
            });
        }
    }
    let (lo, hi) = match mode {
        NormMode::MinMax => (stats.min(), stats.max()),
        NormMode::Quantile => {
            let missing = |l| CodecError::Value {
                arg: "stats",
                message: format!(
                    "quantile mode needs the {} quantile; these statistics have levels {:?}",
                    crate::stats::quantile_key(l),
                    stats.levels()
                ),
            };
            (
                stats.quantile_at(0.01).ok_or_else(|| missing(0.01))?,
                stats.quantile_at(0.99).ok_or_else(|| missing(0.99))?,
            )
        }
        NormMode::MeanStd => {
            let (m, s) = (stats.mean(), stats.std());
            (
                m.iter().zip(&s).map(|(m, s)| m - s).collect(),
                m.iter().zip(&s).map(|(m, s)| m + s).collect(),
            )
        }
    };
    Ok((0..d)
        .map(|j| {
            let used = mask.is_none_or(|m| m[j]);
            let (l, h) = (lo[j], hi[j]);
            let center = 0.5 * (l + h);
            let half = 0.5 * (h - l);
            // A dimension that never varied (or was never seen) carries no scale: map it to 0.
            let gain = if used && half > 0.0 && half.is_finite() && center.is_finite() {
                1.0 / half
            } else {
                0.0
            };
            (
                if used && center.is_finite() {
                    center
                } else {
                    0.0
                },
                gain,
            )
        })
        .collect())
}

fn check(x: &[f64], d: usize) -> Result<()> {
    if !x.len().is_multiple_of(d) {
        return Err(CodecError::Shape {
            arg: "x",
            message: format!("{} values do not split into rows of {d}", x.len()),
        });
    }
    if let Some(at) = crate::first_non_finite(x) {
        return Err(CodecError::Value {
            arg: "x",
            message: format!("x[{}, {}] is {}", at / d, at % d, x[at]),
        });
    }
    Ok(())
}

/// Maps rows of `x` (`n·dim` values) to normalised values; masked (`false`) dims become 0.
pub fn normalize(
    x: &[f64],
    stats: &NormStats,
    mode: NormMode,
    mask: Option<&[bool]>,
    clip: bool,
) -> Result<Vec<f64>> {
    map_dims(x, stats, mode, mask, |v, c, g| {
        let y = (v - c) * g;
        if clip {
            y.clamp(-1.0, 1.0)
        } else {
            y
        }
    })
}

/// The inverse of [`normalize`] (clipping its input first if asked): zero-range dims come back
/// as their constant value, masked dims as 0.
pub fn unnormalize(
    y: &[f64],
    stats: &NormStats,
    mode: NormMode,
    mask: Option<&[bool]>,
    clip: bool,
) -> Result<Vec<f64>> {
    map_dims(y, stats, mode, mask, |v, c, g| {
        let v = if clip { v.clamp(-1.0, 1.0) } else { v };
        if g == 0.0 {
            c
        } else {
            c + v / g
        }
    })
}

/// `f(value, center, gain)` for every value, with its dimension's affine map.
fn map_dims(
    x: &[f64],
    stats: &NormStats,
    mode: NormMode,
    mask: Option<&[bool]>,
    f: impl Fn(f64, f64, f64) -> f64,
) -> Result<Vec<f64>> {
    let d = stats.dim();
    check(x, d)?;
    let a = affine(stats, mode, mask)?;
    Ok(x.iter()
        .enumerate()
        .map(|(i, &v)| f(v, a[i % d].0, a[i % d].1))
        .collect())
}
