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
