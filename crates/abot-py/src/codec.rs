//! `abot_core.codec`: dual-arm padding, normalisation statistics, normalisation, action specs
//! and the unified space.
// PyO3 hands extracted arguments (Vec, PathBuf) over by value.
#![allow(clippy::needless_pass_by_value)]

use crate::array::{fmt_shape, join, output, Input};
use crate::error::{codec_to_py, AbotError};
use abot_codec::layout::{ARM_DIM, GRIPPER, LEFT, POS, RIGHT, ROT, UNIFIED_DIM};
use abot_codec::{
    normalize as core_normalize, unnormalize as core_unnormalize, Arm, NormMode,
    NormStats as CoreStats,
};
use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;

/// What `__reduce__` returns: a constructor and its arguments.
type Reduced<'py, A> = (Bound<'py, PyAny>, A);

fn mask_values(mask: Option<&Bound<'_, PyAny>>) -> PyResult<Option<(Vec<bool>, Vec<usize>)>> {
    let Some(m) = mask else { return Ok(None) };
    if m.is_none() {
        return Ok(None);
    }
    let arr = m
        .cast::<PyArrayDyn<bool>>()
        .map_err(|_| crate::error::type_error("mask", "expected a numpy bool array"))?;
    let ro = arr
        .try_readonly()
        .map_err(|e| AbotError::new_err(format!("mask: {e}")))?;
    Ok(Some((
        ro.as_array().iter().copied().collect(),
        arr.shape().to_vec(),
    )))
}

/// Per-dimension count, mean, std (population, ddof = 0, as lerobot), min, max and
/// quantiles of a stream of rows, accumulated in one pass and mergeable across episodes,
/// workers and datasets.
///
/// count, mean, std, min and max pool exactly. Quantiles come from a bounded-memory mergeable
/// histogram (2^16 bins per dimension, power-of-two widths): each is within 3.1e-5 of the
/// dimension's range of ``numpy.quantile`` on the pooled values (default "linear" method).
#[pyclass(module = "abot_core.codec")]
pub struct NormStats {
    inner: CoreStats,
}

#[pymethods]
impl NormStats {
    #[new]
    #[pyo3(signature = (dim, quantiles = vec![0.01, 0.99]), text_signature = "(dim, quantiles=(0.01, 0.99))")]
    fn new(dim: usize, quantiles: Vec<f64>) -> PyResult<Self> {
        Ok(Self {
            inner: CoreStats::new(dim, &quantiles).map_err(codec_to_py)?,
        })
    }

    /// Adds rows ``x`` (N, dim); ``mask`` (dim,) or (N, dim), False leaves values out.
    /// Returns self.
    ///
    /// Raises:
    ///     AbotError: wrong shapes, NaN/inf (naming the first bad row and column), or
    ///         statistics loaded without their sketch.
    #[pyo3(signature = (x, mask = None))]
    fn update<'py>(
        mut slf: PyRefMut<'py, Self>,
        x: &Bound<'py, PyAny>,
        mask: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<PyRefMut<'py, Self>> {
        let d = slf.inner.dim();
        let x = Input::extract("x", x)?;
        if x.shape().len() != 2 || x.shape()[1] != d {
            return Err(AbotError::new_err(format!(
                "x: expected shape (N, {d}), got {}",
                fmt_shape(x.shape())
            )));
        }
        let mask = mask_values(mask)?;
        if let Some((_, shape)) = &mask {
            if shape.as_slice() != [d] && shape.as_slice() != x.shape() {
                return Err(AbotError::new_err(format!(
                    "mask: expected shape ({d},) or {}, got {}",
                    fmt_shape(x.shape()),
                    fmt_shape(shape)
                )));
            }
        }
        let values = x.values()?;
        let py = slf.py();
        let inner = &mut slf.inner;
        py.detach(|| inner.update(&values, mask.as_ref().map(|(m, _)| m.as_slice())))
            .map_err(codec_to_py)?;
        Ok(slf)
    }

    /// The pooled statistics of self and other (a new object).
    fn merge(&self, other: &Self) -> PyResult<Self> {
        Ok(Self {
            inner: self.inner.merge(&other.inner).map_err(codec_to_py)?,
        })
    }

    /// Values per row.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    /// The quantile levels reported.
    #[getter]
    fn quantiles(&self) -> Vec<f64> {
        self.inner.levels().to_vec()
    }

    /// lerobot's ``stats.json`` keys — mean, std, min, max, count, q01, q99 (0.5 → q50,
    /// 0.999 → q99.9) — as lists of floats per dimension; with ``sketch`` also
    /// ``abot_sketch``, the state that later merges need.
    #[pyo3(signature = (*, sketch = false))]
    fn to_dict<'py>(&self, py: Python<'py>, sketch: bool) -> PyResult<Bound<'py, PyAny>> {
        let text = self.inner.to_json_string(sketch).map_err(codec_to_py)?;
        py.import("json")?.call_method1("loads", (text,))
    }

    /// Reads :meth:`to_dict`'s layout (or a lerobot feature entry). Without
    /// ``abot_sketch`` the result normalises but cannot be updated or merged. ``quantiles``:
    /// the levels to read, each required (default: every quantile key present).
    #[staticmethod]
    #[pyo3(signature = (d, quantiles = None), text_signature = "(d, quantiles=None)")]
    fn from_dict(
        py: Python<'_>,
        d: &Bound<'_, PyDict>,
        quantiles: Option<Vec<f64>>,
    ) -> PyResult<Self> {
        let text: String = py.import("json")?.call_method1("dumps", (d,))?.extract()?;
        Ok(Self {
            inner: CoreStats::from_json_str(&text, quantiles.as_deref(), "d")
                .map_err(codec_to_py)?,
        })
    }

    /// Writes :meth:`to_dict` as JSON.
    #[pyo3(signature = (path, *, sketch = false))]
    fn save(&self, path: PathBuf, sketch: bool) -> PyResult<()> {
        self.inner.save(&path, sketch).map_err(codec_to_py)
    }

    /// Reads a file written by :meth:`save` (or a lerobot stats.json feature entry);
    /// ``quantiles`` as in :meth:`from_dict`.
    #[staticmethod]
    #[pyo3(signature = (path, quantiles = None), text_signature = "(path, quantiles=None)")]
    fn load(path: PathBuf, quantiles: Option<Vec<f64>>) -> PyResult<Self> {
        Ok(Self {
            inner: CoreStats::load(&path, quantiles.as_deref()).map_err(codec_to_py)?,
        })
    }

    fn __repr__(&self) -> String {
        format!(
            "NormStats(dim={}, count={:?})",
            self.inner.dim(),
            self.inner.count()
        )
    }

    /// Pickling (spawned DataLoader workers): the JSON state, sketch included when there is one.
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Reduced<'py, (String, Vec<f64>)>> {
        let me = slf.borrow();
        let text = me
            .inner
            .to_json_string(me.inner.mergeable())
            .map_err(codec_to_py)?;
        let levels = me.inner.levels().to_vec();
        Ok((slf.get_type().getattr("_from_json")?, (text, levels)))
    }

    #[staticmethod]
    fn _from_json(text: &str, quantiles: Vec<f64>) -> PyResult<Self> {
        Ok(Self {
            inner: CoreStats::from_json_str(text, Some(&quantiles), "<pickle>")
                .map_err(codec_to_py)?,
        })
    }
}

fn norm_common<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    stats: &NormStats,
    mode: &str,
    mask: Option<&Bound<'py, PyAny>>,
    clip: bool,
    inverse: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let mode = NormMode::parse(mode).map_err(codec_to_py)?;
    let d = stats.inner.dim();
    let x = Input::extract("x", x)?;
    let lead = x.lead(&[d], "rows of the statistics' dim")?;
    let mask = mask_values(mask)?;
    if let Some((_, shape)) = &mask {
        if shape.as_slice() != [d] {
            return Err(AbotError::new_err(format!(
                "mask: expected shape ({d},), got {}",
                fmt_shape(shape)
            )));
        }
    }
    let values = x.values()?;
    let m = mask.as_ref().map(|(m, _)| m.as_slice());
    let out = py
        .detach(|| {
            if inverse {
                core_unnormalize(&values, &stats.inner, mode, m, clip)
            } else {
                core_normalize(&values, &stats.inner, mode, m, clip)
            }
        })
        .map_err(codec_to_py)?;
    output(py, out, &join(&lead, &[d]), x.is_f32())
}

/// Normalised ``x`` (..., dim): "min_max" maps [min, max] to [-1, 1], "quantile" maps
/// [q01, q99] to [-1, 1] (clipped with ``clip``), "mean_std" gives (x - mean) / std.
/// Dimensions with zero range map to 0, never NaN or inf; masked (False) dimensions stay 0.
#[pyfunction]
#[pyo3(signature = (x, stats, mode = "min_max", mask = None, clip = false))]
fn normalize<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    stats: &NormStats,
    mode: &str,
    mask: Option<&Bound<'py, PyAny>>,
    clip: bool,
) -> PyResult<Bound<'py, PyAny>> {
    norm_common(py, x, stats, mode, mask, clip, false)
}

/// The inverse of :func:`normalize` with the same arguments: zero-range dimensions return
/// their constant value, masked dimensions 0.
#[pyfunction]
#[pyo3(signature = (x, stats, mode = "min_max", mask = None, clip = false))]
fn unnormalize<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    stats: &NormStats,
    mode: &str,
    mask: Option<&Bound<'py, PyAny>>,
    clip: bool,
) -> PyResult<Bound<'py, PyAny>> {
    norm_common(py, x, stats, mode, mask, clip, true)
}

fn arm(name: &str) -> PyResult<Arm> {
    Arm::parse(name).map_err(codec_to_py)
}

/// One arm's values (..., 7) in the unified layout (..., 14), zeros in the other half, and
/// the (14,) mask of the dims that carry data.
#[pyfunction]
#[pyo3(signature = (x, arm = "right"))]
fn pad_to_dual<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    arm: &str,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let a = self::arm(arm)?;
    let x = Input::extract("x", x)?;
    let lead = x.lead(&[ARM_DIM], "one arm's [dx, dy, dz, rx, ry, rz, g]")?;
    let (out, mask) = abot_codec::pad_to_dual(&x.values()?, a).map_err(codec_to_py)?;
    let mask = numpy::PyArray1::from_slice(py, &mask).into_any();
    Ok((
        output(py, out, &join(&lead, &[UNIFIED_DIM]), x.is_f32())?,
        mask,
    ))
}

/// The inverse of :func:`pad_to_dual`: the arm's half (..., 7) of ``x`` (..., 14).
#[pyfunction]
#[pyo3(signature = (x, arm = "right"))]
fn unpad_from_dual<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    arm: &str,
) -> PyResult<Bound<'py, PyAny>> {
    let a = self::arm(arm)?;
    let x = Input::extract("x", x)?;
    let lead = x.lead(&[UNIFIED_DIM], "the unified [left | right] layout")?;
    let out = abot_codec::unpad_from_dual(&x.values()?, a).map_err(codec_to_py)?;
    output(py, out, &join(&lead, &[ARM_DIM]), x.is_f32())
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // The unified layout's offsets, so that Python names them instead of repeating numbers.
    for (name, value) in [
        ("UNIFIED_DIM", UNIFIED_DIM),
        ("ARM_DIM", ARM_DIM),
        ("LEFT", LEFT),
        ("RIGHT", RIGHT),
        ("POS", POS),
        ("ROT", ROT),
        ("GRIPPER", GRIPPER),
    ] {
        m.add(name, value)?;
    }
    m.add_class::<NormStats>()?;
    m.add_function(wrap_pyfunction!(normalize, m)?)?;
    m.add_function(wrap_pyfunction!(unnormalize, m)?)?;
    m.add_function(wrap_pyfunction!(pad_to_dual, m)?)?;
    m.add_function(wrap_pyfunction!(unpad_from_dual, m)?)?;
    register_spec(m)
}

/// What each value of a source's action and state vectors means, validated.
///
/// Layout (TOML shown; JSON and dicts take the same keys)::
///
///     action_dim = 7
///     state_dim = 8
///     ignore = []                      # action indices the unified space drops
///     [[arms]]                         # one or two
///     side = "right"                   # single-arm sources: right
///     action = { type = "delta", frame = "base", position = [0, 3], rotation = [3, 6],
///                repr = "rotvec", position_scale = 1.0, rotation_scale = 1.0 }
///     #  or { type = "absolute", position = [...], rotation = [...], repr = "..." }
///     #  or { type = "joints", indices = [0, 7] }          (targets of the state's chain)
///     state = { type = "pose", position = [0, 3], rotation = [3, 6], repr = "rotvec" }
///     #  or { type = "pose", position = [0, 3], fixed_rotation = [rx, ry, rz] }
///     #  or { type = "joints", indices = [0, 7], urdf = "...", base_link = "...",
///     #       tip_link = "...", tcp = [x, y, z, roll, pitch, yaw] }
///     gripper = { action = 6, state = 6, open = -1.0, closed = 1.0 }
///     #  optional state_open / state_closed where the state's scale differs from the action's
///
/// ``position_scale`` is metres and ``rotation_scale`` radians (rotation vectors only) per
/// action unit, e.g. 0.05 and 0.5 for robosuite's OSC controller.
///
/// Slices are ``[start, end)``. A rotation absent from a delta or absolute action means no
/// rotation is commanded. Every action index must belong to an arm or to ``ignore``.
///
/// Raises:
///     AbotError: overlapping slices, a rotation without ``repr`` (or of the wrong width), a
///         gripper whose open and closed values coincide, indices beyond the vectors, action
///         indices nobody describes, unknown fields, unreadable files.
#[pyclass(frozen, module = "abot_core.codec")]
pub struct ActionSpec {
    inner: abot_codec::spec::Resolved,
}

fn resolved(spec: abot_codec::ActionSpec) -> PyResult<ActionSpec> {
    Ok(ActionSpec {
        inner: spec.resolve().map_err(codec_to_py)?,
    })
}

#[pymethods]
impl ActionSpec {
    /// Reads and validates a .toml or .json spec file.
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        resolved(abot_codec::ActionSpec::load(&path).map_err(codec_to_py)?)
    }

    /// Parses and validates TOML text.
    #[staticmethod]
    fn from_toml(text: &str) -> PyResult<Self> {
        resolved(abot_codec::ActionSpec::from_toml(text, "<toml>").map_err(codec_to_py)?)
    }

    /// Parses and validates JSON text.
    #[staticmethod]
    fn from_json(text: &str) -> PyResult<Self> {
        resolved(abot_codec::ActionSpec::from_json(text, "<json>").map_err(codec_to_py)?)
    }

    /// Validates a dict with the TOML/JSON layout.
    #[staticmethod]
    fn from_dict(py: Python<'_>, d: &Bound<'_, PyDict>) -> PyResult<Self> {
        let text: String = py.import("json")?.call_method1("dumps", (d,))?.extract()?;
        resolved(abot_codec::ActionSpec::from_json(&text, "<dict>").map_err(codec_to_py)?)
    }

    /// The spec as TOML text.
    fn to_toml(&self) -> PyResult<String> {
        self.inner.spec.to_toml().map_err(codec_to_py)
    }

    /// The spec as JSON text.
    fn to_json(&self) -> PyResult<String> {
        self.inner.spec.to_json().map_err(codec_to_py)
    }

    /// The spec as a dict.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py.import("json")?.call_method1("loads", (self.to_json()?,))
    }

    /// Writes TOML or JSON, after the file's extension.
    fn save(&self, path: PathBuf) -> PyResult<()> {
        let text = match path.extension().and_then(|e| e.to_str()) {
            Some("toml") => self.to_toml()?,
            Some("json") => self.to_json()?,
            _ => {
                return Err(AbotError::new_err(format!(
                    "{}: expected a .toml or .json file",
                    path.display()
                )))
            }
        };
        std::fs::write(&path, text)
            .map_err(|e| AbotError::new_err(format!("{}: cannot write: {e}", path.display())))
    }

    /// Length of the native action vector.
    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.spec.action_dim
    }

    /// Length of the native state vector.
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.spec.state_dim
    }

    /// The (14,) mask of the unified dims this source fills.
    #[getter]
    fn mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        numpy::PyArray1::from_slice(py, &abot_codec::unified::mask(&self.inner)).into_any()
    }

    /// Pickling (spawned DataLoader workers): the spec's JSON, validated again on load.
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Reduced<'py, (String,)>> {
        let text = slf.borrow().to_json()?;
        Ok((slf.get_type().getattr("from_json")?, (text,)))
    }
}

fn rows(x: &Input<'_>, dim: usize, what: &str) -> PyResult<usize> {
    match x.shape() {
        [n, d] if *d == dim => Ok(*n),
        s => Err(AbotError::new_err(format!(
            "{}: expected shape (T, {dim}) for {what}, got {}",
            x.name,
            fmt_shape(s)
        ))),
    }
}

/// Native actions (T, action_dim) and the states (T, state_dim) they were taken in to
/// unified actions (T, 14) and the (14,) mask: per arm the end-effector-frame step
/// [dx, dy, dz, rx, ry, rz] from the state's pose to the commanded one, and the gripper in
/// [0 open, 1 closed]. Joint-space sources go through forward kinematics.
#[pyfunction]
fn to_unified<'py>(
    py: Python<'py>,
    actions: &Bound<'py, PyAny>,
    states: &Bound<'py, PyAny>,
    spec: &ActionSpec,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let (a, s) = (
        Input::extract("actions", actions)?,
        Input::extract("states", states)?,
    );
    let n = rows(&a, spec.inner.spec.action_dim, "native actions")?;
    rows(&s, spec.inner.spec.state_dim, "native states")?;
    let (av, sv) = (a.values()?, s.values()?);
    let (out, mask) = py
        .detach(|| abot_codec::to_unified(&av, &sv, &spec.inner))
        .map_err(codec_to_py)?;
    Ok((
        output(py, out, &[n, UNIFIED_DIM], false)?,
        numpy::PyArray1::from_slice(py, &mask).into_any(),
    ))
}

/// Absolute end-effector poses (T, 14) per arm in the base frame, [x, y, z, rx, ry, rz, g].
#[pyfunction]
fn unified_state<'py>(
    py: Python<'py>,
    states: &Bound<'py, PyAny>,
    spec: &ActionSpec,
) -> PyResult<Bound<'py, PyAny>> {
    let s = Input::extract("states", states)?;
    let n = rows(&s, spec.inner.spec.state_dim, "native states")?;
    let sv = s.values()?;
    let out = py
        .detach(|| abot_codec::unified_state(&sv, &spec.inner))
        .map_err(codec_to_py)?;
    output(py, out, &[n, UNIFIED_DIM], false)
}

/// Unified actions (T, 14) back to native actions (T, action_dim), given the states each was
/// predicted in; ignored indices are 0 and quaternions come out with w >= 0. Joint targets come
/// from inverse kinematics seeded at the state's joints: exact for 6-joint arms away from
/// singularities; for redundant arms one solution of the family, the one nearest the state.
///
/// Raises:
///     AbotError: a pose inverse kinematics cannot reach (naming the row).
#[pyfunction]
fn from_unified<'py>(
    py: Python<'py>,
    unified: &Bound<'py, PyAny>,
    states: &Bound<'py, PyAny>,
    spec: &ActionSpec,
) -> PyResult<Bound<'py, PyAny>> {
    let (u, s) = (
        Input::extract("unified", unified)?,
        Input::extract("states", states)?,
    );
    let n = rows(&u, UNIFIED_DIM, "unified actions")?;
    rows(&s, spec.inner.spec.state_dim, "native states")?;
    let (uv, sv) = (u.values()?, s.values()?);
    let out = py
        .detach(|| abot_codec::from_unified(&uv, &sv, &spec.inner))
        .map_err(codec_to_py)?;
    output(py, out, &[n, spec.inner.spec.action_dim], false)
}

pub fn register_spec(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ActionSpec>()?;
    m.add_function(wrap_pyfunction!(to_unified, m)?)?;
    m.add_function(wrap_pyfunction!(unified_state, m)?)?;
    m.add_function(wrap_pyfunction!(from_unified, m)?)?;
    Ok(())
}
