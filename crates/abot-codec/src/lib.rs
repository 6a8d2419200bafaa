//! Action codec: source action specs, the unified 14-D action space, dual-arm padding,
//! normalisation statistics and the FAST action tokenizer.

pub mod dual;
pub mod error;
pub mod fast;
pub mod normalize;
pub mod stats;

pub use dual::{pad_to_dual, unpad_from_dual, Arm};
pub use error::{CodecError, Result};
pub use normalize::{normalize, unnormalize, NormMode};
pub use stats::NormStats;
