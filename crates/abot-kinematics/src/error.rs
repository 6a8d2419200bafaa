//! The crate's one error type.

use thiserror::Error;

/// What is wrong with one item (one quaternion, one matrix, one pose pair) of a batch.
///
/// Batch functions report the first faulty item as [`KinError::Item`] with its flat index, so
/// that a caller holding the array's shape can name the exact element.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Fault {
    /// A NaN or an infinity at this component of the item.
    #[error("non-finite value {value} at component {component}")]
    NonFinite {
        /// Position inside the item (0-based, row-major for matrices).
        component: usize,
        /// The offending value (NaN or ±inf).
        value: f64,
    },
    /// A quaternion whose four components are all zero.
    #[error("zero-norm quaternion")]
    ZeroNorm,
    /// A matrix that is not a rotation: its determinant is not positive.
    #[error("determinant {det} <= 0 (a reflection or a singular matrix, not a rotation)")]
    NonPositiveDet {
        /// The determinant found.
        det: f64,
    },
    /// A rotation vector whose norm overflows a float.
    #[error("the rotation vector's norm overflows (angle not finite)")]
    Overflow,
    /// The SVD that projects a matrix onto the rotations did not converge.
    #[error("the SVD projecting this matrix onto the rotations did not converge")]
    NoConvergence,
    /// A 6-D rotation whose two columns do not span a plane.
    #[error("degenerate 6-D rotation: {why}")]
    Degenerate6d {
        /// Which column failed.
        why: &'static str,
    },
}

/// Every error of this crate.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum KinError {
    /// One item of a batch argument is invalid.
    #[error("{arg}: item {index}: {fault}")]
    Item {
        /// The argument's name.
        arg: &'static str,
        /// Flat index of the item over the leading (batch) dimensions.
        index: usize,
        /// What is wrong with it.
        fault: Fault,
    },
    /// An array has the wrong number of values for the shape the call needs.
    #[error("{arg}: {message}")]
    Shape {
        /// The argument's name.
        arg: &'static str,
        /// What was expected and what was found.
        message: String,
    },
    /// An option string (`repr`, `seq`, `frame`, `mode`) is not one we know.
    #[error("{arg}: unknown value {value:?}; expected {expected}")]
    UnknownOption {
        /// The argument's name.
        arg: &'static str,
        /// The value given.
        value: String,
        /// The accepted values.
        expected: &'static str,
    },
    /// A URDF document is malformed or does not describe the asked-for chain.
    #[error("URDF {source_name}: {element}: {message}")]
    Urdf {
        /// The file path, or `<string>` for XML given inline.
        source_name: String,
        /// The element at fault, e.g. `joint "elbow" (line 42)`.
        element: String,
        /// What is wrong.
        message: String,
    },
    /// The joint vector passed to forward kinematics has the wrong length.
    #[error("q: expected {expected} joint values in the last dimension, got {got}")]
    JointCount {
        /// The chain's degrees of freedom.
        expected: usize,
        /// The size found.
        got: usize,
    },
}

/// Result alias used throughout the crate.
pub type Result<T, E = KinError> = std::result::Result<T, E>;

impl KinError {
    pub(crate) fn shape(arg: &'static str, message: impl Into<String>) -> Self {
        Self::Shape {
            arg,
            message: message.into(),
        }
    }
}
