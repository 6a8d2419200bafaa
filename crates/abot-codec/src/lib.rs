//! Action codec: source action specs, the unified 14-D action space, dual-arm padding,
//! normalisation statistics and the FAST action tokenizer.

mod bpe;
mod dct;
pub mod dual;
pub mod error;
pub mod fast;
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
    // A value is NaN or infinite when its exponent bits are all ones; adding one to that field
    // then carries into the sign bit, and nothing else does. Integer adds and ors vectorise on
    // any x86-64, where comparing floats and gathering the flags did not.
    const EXP: u64 = 0x7ff << 52;
    let bad = |b: &[f64]| {
        b.iter()
            .fold(0, |acc, v| acc | ((v.to_bits() & EXP) + (1 << 52)))
            >> 63
            == 1
    };
    let block = x.chunks(64).position(bad)?;
    x[block * 64..]
        .iter()
        .position(|v| !v.is_finite())
        .map(|i| block * 64 + i)
}
