//! Rotations, SE(3) pose deltas and URDF forward kinematics for robot action data.
//!
//! Pure Rust (no Python): every batch function takes flat `f64` slices, validates every item,
//! and reports the first bad one by index. Batches above a few thousand items run on rayon's
//! pool (see [`parallel`]).

pub mod chain;
pub mod error;
pub mod parallel;
pub mod pose;
pub mod rotation;
pub mod urdf;

pub use chain::Chain;
pub use error::{Fault, KinError, Result};
pub use pose::{delta_eef, integrate_deltas, rebase_deltas, Frame, Mode};
pub use rotation::{convert, EulerSeq, Repr};
pub use urdf::Urdf;
