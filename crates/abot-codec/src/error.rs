//! The crate's one error type.

use thiserror::Error;

/// Every error of this crate.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CodecError {
    /// An argument has the wrong shape or size.
    #[error("{arg}: {message}")]
    Shape {
        /// The argument's name.
        arg: &'static str,
        /// What was expected and what was found.
        message: String,
    },
    /// A value is invalid (NaN, out of range, unknown option, ...).
    #[error("{arg}: {message}")]
    Value {
        /// The argument's name.
        arg: &'static str,
        /// What is wrong, naming the first bad index.
        message: String,
    },
    /// FAST decoding failed for one chunk (strict mode).
    #[error("tokens[{chunk}]: {message}")]
    Decode {
        /// Index of the chunk in the batch.
        chunk: usize,
        /// What is wrong.
        message: String,
    },
    /// A file (spec, statistics, tokenizer) cannot be read, written or understood.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// An error of the kinematics core (rotations, FK).
    #[error(transparent)]
    Kinematics(#[from] abot_kinematics::KinError),
}

/// Result alias used throughout the crate.
pub type Result<T, E = CodecError> = std::result::Result<T, E>;
