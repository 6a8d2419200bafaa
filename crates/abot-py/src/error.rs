//! The one place where core errors become Python exceptions.

use abot_codec::CodecError;
use abot_kinematics::KinError;
use pyo3::create_exception;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::PyErr;

create_exception!(
    abot_core,
    AbotError,
    PyValueError,
    "Invalid input to an abot_core function: names the argument and the first bad index."
);
create_exception!(
    abot_core,
    UrdfError,
    AbotError,
    "A URDF that is malformed or lacks the asked-for chain: names the file and the element."
);

/// The leading (batch) shape of each array argument, to turn flat item indices into `arg[i, j]`.
pub type Shapes<'a> = &'a [(&'static str, &'a [usize])];

/// `arg[i, j]` for flat item `flat` of an array whose leading shape is `lead`.
pub fn nd_index(arg: &str, flat: usize, lead: &[usize]) -> String {
    if lead.is_empty() {
        return arg.to_owned();
    }
    let mut idx = vec![0; lead.len()];
    let mut rest = flat;
    for (k, &d) in lead.iter().enumerate().rev() {
        if d > 0 {
            idx[k] = rest % d;
            rest /= d;
        }
    }
    let parts: Vec<String> = idx.iter().map(ToString::to_string).collect();
    format!("{arg}[{}]", parts.join(", "))
}

/// Maps a core error to `AbotError` / `UrdfError` (both `ValueError`s).
pub fn to_py(err: KinError, shapes: Shapes<'_>) -> PyErr {
    match err {
        KinError::Item { arg, index, fault } => {
            let lead = shapes
                .iter()
                .find(|(name, _)| *name == arg)
                .map_or(&[][..], |(_, s)| *s);
            AbotError::new_err(format!("{}: {fault}", nd_index(arg, index, lead)))
        }
        e @ KinError::Urdf { .. } => UrdfError::new_err(e.to_string()),
        e => AbotError::new_err(e.to_string()),
    }
}

/// A `TypeError` naming the argument.
pub fn type_error(arg: &str, message: impl std::fmt::Display) -> PyErr {
    PyTypeError::new_err(format!("{arg}: {message}"))
}

/// Maps a codec error to `AbotError` (a `ValueError`); kinematics errors inside it keep their
/// own mapping.
pub fn codec_to_py(err: CodecError) -> PyErr {
    match err {
        CodecError::Kinematics(e) => to_py(e, &[]),
        e => AbotError::new_err(e.to_string()),
    }
}
