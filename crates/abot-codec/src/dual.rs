//! Dual-arm padding: a single arm's 7 values into the 14-value `[left | right]` layout.

use crate::error::{CodecError, Result};
use crate::layout::{ARM_DIM, LEFT, RIGHT, UNIFIED_DIM};

/// Which half of the unified vector an arm fills.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arm {
    /// Values 0..7.
    Left,
    /// Values 7..14 (where single-arm data goes).
    Right,
}

impl Arm {
    /// Parses `"left"` or `"right"`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "left" => Ok(Self::Left),
            "right" => Ok(Self::Right),
            _ => Err(CodecError::Value {
                arg: "arm",
                message: format!("unknown value {s:?}; expected 'left' or 'right'"),
            }),
        }
    }

    /// First index of this arm's half.
    #[must_use]
    pub fn offset(self) -> usize {
        match self {
            Self::Left => LEFT,
            Self::Right => RIGHT,
        }
    }
}

/// `x` (n·7 values) into n·14 values with zeros in the other arm's half, and the (14,) mask.
pub fn pad_to_dual(x: &[f64], arm: Arm) -> Result<(Vec<f64>, [bool; UNIFIED_DIM])> {
    if !x.len().is_multiple_of(ARM_DIM) {
        return Err(CodecError::Shape {
            arg: "x",
            message: format!("{} values do not split into rows of {ARM_DIM}", x.len()),
        });
    }
    finite(x, ARM_DIM)?;
    let o = arm.offset();
    let mut out = vec![0.0; x.len() * 2];
    for (row, src) in out
        .chunks_exact_mut(UNIFIED_DIM)
        .zip(x.chunks_exact(ARM_DIM))
    {
        row[o..o + ARM_DIM].copy_from_slice(src);
    }
    let mut mask = [false; UNIFIED_DIM];
    mask[o..o + ARM_DIM].fill(true);
    Ok((out, mask))
}

/// The inverse of [`pad_to_dual`]: one arm's half of n·14 values.
pub fn unpad_from_dual(x: &[f64], arm: Arm) -> Result<Vec<f64>> {
    if !x.len().is_multiple_of(UNIFIED_DIM) {
        return Err(CodecError::Shape {
            arg: "x",
            message: format!("{} values do not split into rows of {UNIFIED_DIM}", x.len()),
        });
    }
    finite(x, UNIFIED_DIM)?;
    let o = arm.offset();
    Ok(x.chunks_exact(UNIFIED_DIM)
        .flat_map(|row| row[o..o + ARM_DIM].iter().copied())
        .collect())
}

fn finite(x: &[f64], width: usize) -> Result<()> {
    match crate::first_non_finite(x) {
        Some(at) => Err(CodecError::Value {
            arg: "x",
            message: format!("x[{}, {}] is {}", at / width, at % width, x[at]),
        }),
        None => Ok(()),
    }
}
