//! numpy arrays in and out: float32/float64, any layout, any leading dims.

use crate::error::{type_error, AbotError};
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{
    IntoPyArray, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn,
    PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use std::borrow::Cow;

enum Held<'py> {
    F64(PyReadonlyArrayDyn<'py, f64>),
    F32(PyReadonlyArrayDyn<'py, f32>),
}

/// A validated array argument.
pub struct Input<'py> {
    held: Held<'py>,
    /// The argument's name, for error messages.
    pub name: &'static str,
}

impl<'py> Input<'py> {
    /// Accepts float32/float64 arrays (any strides, read-only too) and converts other sequences
    /// with `numpy.asarray(x, dtype=float64)`; arrays of other dtypes are a `TypeError`.
    pub fn extract(name: &'static str, obj: &Bound<'py, PyAny>) -> PyResult<Self> {
        let borrow = |e: numpy::BorrowError| AbotError::new_err(format!("{name}: {e}"));
        if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
            return Ok(Self {
                held: Held::F64(a.try_readonly().map_err(borrow)?),
                name,
            });
        }
        if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
            return Ok(Self {
                held: Held::F32(a.try_readonly().map_err(borrow)?),
                name,
            });
        }
        if let Ok(a) = obj.cast::<PyUntypedArray>() {
            // Other float layouts (float16, non-native byte order) convert without loss.
            if a.dtype().kind() != b'f' {
                return Err(type_error(
                    name,
                    format!(
                        "expected a float32 or float64 array, got dtype {}",
                        a.dtype()
                    ),
                ));
            }
        }
        let py = obj.py();
        let converted = py
            .import("numpy")?
            .call_method1("asarray", (obj, "float64"))
            .map_err(|e| type_error(name, format!("expected an array of floats ({e})")))?;
        let a = converted
            .cast_into::<PyArrayDyn<f64>>()
            .map_err(|_| type_error(name, "expected an array of floats"))?;
        Ok(Self {
            held: Held::F64(a.try_readonly().map_err(borrow)?),
            name,
        })
    }

    /// The array's shape.
    pub fn shape(&self) -> &[usize] {
        match &self.held {
            Held::F64(a) => a.shape(),
            Held::F32(a) => a.shape(),
        }
    }

    /// Whether the input was float32 (results are then float32 too).
    pub fn is_f32(&self) -> bool {
        matches!(self.held, Held::F32(_))
    }

    /// The values in C order as float64: borrowed for contiguous float64, copied otherwise
    /// (a `MemoryError` if the copy does not fit, e.g. a huge broadcast view).
    pub fn values(&self) -> PyResult<Cow<'_, [f64]>> {
        fn copy<T: Copy>(
            view: &numpy::ndarray::ArrayViewD<'_, T>,
            f: impl Fn(T) -> f64,
        ) -> PyResult<Vec<f64>> {
            let mut v = Vec::new();
            v.try_reserve_exact(view.len()).map_err(|_| {
                pyo3::exceptions::PyMemoryError::new_err(format!(
                    "cannot copy {} values",
                    view.len()
                ))
            })?;
            v.extend(view.iter().map(|&x| f(x)));
            Ok(v)
        }
        Ok(match &self.held {
            Held::F64(a) => {
                let view = a.as_array();
                match view.to_slice() {
                    Some(s) => Cow::Borrowed(s),
                    None => Cow::Owned(copy(&view, |x| x)?),
                }
            }
            Held::F32(a) => Cow::Owned(copy(&a.as_array(), f64::from)?),
        })
    }

    /// Checks that the trailing dims equal `tail` and returns the leading dims.
    pub fn lead(&self, tail: &[usize], what: &str) -> PyResult<Vec<usize>> {
        let s = self.shape();
        if s.len() < tail.len() || s[s.len() - tail.len()..] != *tail {
            return Err(AbotError::new_err(format!(
                "{}: expected shape (..., {}) for {what}, got {}",
                self.name,
                tail.iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join(", "),
                fmt_shape(s)
            )));
        }
        Ok(s[..s.len() - tail.len()].to_vec())
    }
}

/// `(2, 3)`-style shape text.
pub fn fmt_shape(s: &[usize]) -> String {
    match s {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            s.iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// Wraps `data` as a new array of `shape` without copying (float32 if asked, which converts).
pub fn output<'py>(
    py: Python<'py>,
    data: Vec<f64>,
    shape: &[usize],
    f32: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let bad =
        |e: numpy::ndarray::ShapeError| AbotError::new_err(format!("internal shape error: {e}"));
    if f32 {
        let v: Vec<f32> = data.iter().map(|&x| x as f32).collect();
        Ok(ArrayD::from_shape_vec(IxDyn(shape), v)
            .map_err(bad)?
            .into_pyarray(py)
            .into_any())
    } else {
        Ok(ArrayD::from_shape_vec(IxDyn(shape), data)
            .map_err(bad)?
            .into_pyarray(py)
            .into_any())
    }
}

/// `lead` followed by `tail`.
pub fn join(lead: &[usize], tail: &[usize]) -> Vec<usize> {
    lead.iter().chain(tail).copied().collect()
}
