//! Action codec: source action specs, the unified 14-D action space, dual-arm padding,
//! normalisation statistics and the FAST action tokenizer.

mod bpe;
mod dct;
pub mod dual;
pub mod error;
pub mod fast;
pub mod layout;
pub mod normalize;
pub mod spec;
pub mod stats;
pub mod unified;

pub use dual::{pad_to_dual, unpad_from_dual, Arm};
pub use error::{CodecError, Result};
pub use normalize::{normalize, unnormalize, NormMode};
pub use spec::ActionSpec;
pub use stats::NormStats;
pub use unified::{from_unified, to_unified, unified_state};

/// Index of the first NaN or infinity in `x`. Blocks of 64 are scanned without an early exit,
/// which vectorises; only the block that fails is searched value by value.
pub(crate) fn first_non_finite(x: &[f64]) -> Option<usize> {
    let bad = |b: &[f64]| b.iter().fold(false, |acc, v| acc | !v.is_finite());
    let block = x.chunks(64).position(bad)?;
    x[block * 64..]
        .iter()
        .position(|v| !v.is_finite())
        .map(|i| block * 64 + i)
}
