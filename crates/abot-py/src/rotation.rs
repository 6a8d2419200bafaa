//! `abot_core.rotation`: conversions between rotation representations.

use crate::array::{join, output, Input};
use crate::error::to_py;
use crate::error::AbotError;
use abot_kinematics::rotation::{convert, rotvec_continuous as continuous, EulerSeq, Repr};
use pyo3::prelude::*;

/// Trailing dims of one rotation in `repr`.
pub fn tail(repr: Repr) -> Vec<usize> {
    match repr {
        Repr::Matrix => vec![3, 3],
        r => vec![r.width()],
    }
}

pub fn parse_repr(name: &str) -> PyResult<Repr> {
    Repr::parse(name).map_err(|e| to_py(e, &[]))
}

fn run<'py>(
    py: Python<'py>,
    arg: &'static str,
    x: &Bound<'py, PyAny>,
    src: Repr,
    dst: Repr,
) -> PyResult<Bound<'py, PyAny>> {
    let x = Input::extract(arg, x)?;
    let lead = x.lead(&tail(src), &describe(src))?;
    let values = x.values()?;
    let out = py
        .detach(|| convert(arg, &values, src, dst))
        .map_err(|e| to_py(e, &[(arg, &lead)]))?;
    output(py, out, &join(&lead, &tail(dst)), x.is_f32())
}

fn describe(r: Repr) -> String {
    match r {
        Repr::Rotvec => "rotation vectors".into(),
        Repr::QuatXyzw | Repr::QuatWxyz => "quaternions".into(),
        Repr::Matrix => "rotation matrices".into(),
        Repr::Rot6d => "6-D rotations".into(),
        Repr::Euler(_) => "Euler angles".into(),
    }
}

fn quat(scalar_first: bool) -> Repr {
    if scalar_first {
        Repr::QuatWxyz
    } else {
        Repr::QuatXyzw
    }
}

fn euler(seq: &str) -> PyResult<Repr> {
    Ok(Repr::Euler(
        EulerSeq::parse(seq).map_err(|e| to_py(e, &[]))?,
    ))
}

/// Rotation vectors (..., 3) of quaternions (..., 4), scalar last (x, y, z, w) unless
/// ``scalar_first``. Quaternions are normalised; q and -q give the same result.
///
/// Raises:
///     AbotError: zero-norm, NaN or inf quaternion; last dim not 4.
#[pyfunction]
#[pyo3(signature = (q, *, scalar_first = false))]
pub fn quat_to_rotvec<'py>(
    py: Python<'py>,
    q: &Bound<'py, PyAny>,
    scalar_first: bool,
) -> PyResult<Bound<'py, PyAny>> {
    run(py, "q", q, quat(scalar_first), Repr::Rotvec)
}

/// Unit quaternions (..., 4) of rotation vectors (..., 3); w < 0 when |r| > π, as scipy.
#[pyfunction]
#[pyo3(signature = (r, *, scalar_first = false))]
pub fn rotvec_to_quat<'py>(
    py: Python<'py>,
    r: &Bound<'py, PyAny>,
    scalar_first: bool,
) -> PyResult<Bound<'py, PyAny>> {
    run(py, "r", r, Repr::Rotvec, quat(scalar_first))
}

/// Rotation vectors (..., 3) of matrices (..., 3, 3). A matrix that is not orthonormal
/// (scipy 1.17's test: |M Mᵀ - I| > 1e-12 + 1e-5·I anywhere) is projected onto the nearest
/// rotation by SVD first.
///
/// Raises:
///     AbotError: det(m) <= 0, NaN or inf.
#[pyfunction]
pub fn matrix_to_rotvec<'py>(
    py: Python<'py>,
    m: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    run(py, "m", m, Repr::Matrix, Repr::Rotvec)
}

/// Rotation matrices (..., 3, 3) of rotation vectors (..., 3).
#[pyfunction]
pub fn rotvec_to_matrix<'py>(
    py: Python<'py>,
    r: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    run(py, "r", r, Repr::Rotvec, Repr::Matrix)
}

/// Rotation vectors (..., 3) of Euler angles (..., 3) in radians. ``seq`` as scipy: three of
/// 'xyz' (extrinsic) or 'XYZ' (intrinsic), e.g. 'xyz' (= URDF rpy), 'ZYX', 'zxz'.
#[pyfunction]
pub fn euler_to_rotvec<'py>(
    py: Python<'py>,
    e: &Bound<'py, PyAny>,
    seq: &str,
) -> PyResult<Bound<'py, PyAny>> {
    run(py, "e", e, euler(seq)?, Repr::Rotvec)
}

/// Euler angles (..., 3) in radians: first and third in [-π, π], the second in [0, π]
/// (symmetric sequences) or [-π/2, π/2].
///
/// The decomposition reproduces the rotation to round-off everywhere, gimbal lock included.
/// Within about 1e-7 rad of gimbal lock only the sum (or difference) of the first and third
/// angles is well defined, and how it is split is round-off; scipy instead sets the third angle
/// to 0 there (and warns), losing up to 1e-7 rad of accuracy. Angles can therefore differ from
/// scipy's near gimbal lock while the rotations agree; exactly at it the third angle is 0.
#[pyfunction]
pub fn rotvec_to_euler<'py>(
    py: Python<'py>,
    r: &Bound<'py, PyAny>,
    seq: &str,
) -> PyResult<Bound<'py, PyAny>> {
    run(py, "r", r, Repr::Rotvec, euler(seq)?)
}

/// Rotation vectors (..., 3) of 6-D rotations (..., 6) = [R[:, 0], R[:, 1]], made
/// orthonormal by Gram–Schmidt (so raw network outputs are fine).
///
/// Raises:
///     AbotError: a zero first column, or a second column parallel to it.
#[pyfunction]
pub fn rot6d_to_rotvec<'py>(py: Python<'py>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    run(py, "x", x, Repr::Rot6d, Repr::Rotvec)
}

/// 6-D rotations (..., 6) = [R[:, 0], R[:, 1]] (the first two columns of R).
#[pyfunction]
pub fn rotvec_to_rot6d<'py>(py: Python<'py>, r: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    run(py, "r", r, Repr::Rotvec, Repr::Rot6d)
}

/// Rotation vectors (..., 3) of rotations in ``repr``: 'rotvec', 'quat_xyzw', 'quat_wxyz',
/// 'matrix' (..., 3, 3), 'rot6d' or 'euler_<seq>' (e.g. 'euler_xyz', 'euler_ZYX').
#[pyfunction]
#[pyo3(name = "to_rotvec")]
pub fn to_rotvec_py<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    repr: &str,
) -> PyResult<Bound<'py, PyAny>> {
    run(py, "x", x, parse_repr(repr)?, Repr::Rotvec)
}

/// Rotations in ``repr`` (see :func:`to_rotvec`) of rotation vectors (..., 3).
#[pyfunction]
pub fn from_rotvec<'py>(
    py: Python<'py>,
    r: &Bound<'py, PyAny>,
    repr: &str,
) -> PyResult<Bound<'py, PyAny>> {
    run(py, "r", r, Repr::Rotvec, parse_repr(repr)?)
}

/// Rotation vectors along trajectories ``r`` (..., T, 3) made continuous in time: each row
/// becomes the equivalent vector (θ + 2πn) r̂ nearest the row before it. The rotations are
/// unchanged but |r| may leave [0, π] — this removes the flips of the canonical form near
/// θ = π, where nearby rotations have opposite vectors. Copies.
///
/// Raises:
///     AbotError: a shape that is not (..., T, 3), NaN/inf (naming the first bad row).
#[pyfunction]
pub fn rotvec_continuous<'py>(
    py: Python<'py>,
    r: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let x = Input::extract("r", r)?;
    let lead = x.lead(&[3], "rotation vectors")?;
    let Some(&t) = lead.last() else {
        return Err(AbotError::new_err(
            "r: expected shape (..., T, 3) for trajectories of rotation vectors, got (3,)",
        ));
    };
    let values = x.values()?;
    if t == 0 {
        return output(py, values.into_owned(), &join(&lead, &[3]), x.is_f32());
    }
    let out = py
        .detach(|| continuous("r", &values, t))
        .map_err(|e| to_py(e, &[("r", &lead)]))?;
    output(py, out, &join(&lead, &[3]), x.is_f32())
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(rotvec_continuous, m)?)?;
    m.add_function(wrap_pyfunction!(quat_to_rotvec, m)?)?;
    m.add_function(wrap_pyfunction!(rotvec_to_quat, m)?)?;
    m.add_function(wrap_pyfunction!(matrix_to_rotvec, m)?)?;
    m.add_function(wrap_pyfunction!(rotvec_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(euler_to_rotvec, m)?)?;
    m.add_function(wrap_pyfunction!(rotvec_to_euler, m)?)?;
    m.add_function(wrap_pyfunction!(rot6d_to_rotvec, m)?)?;
    m.add_function(wrap_pyfunction!(rotvec_to_rot6d, m)?)?;
    m.add_function(wrap_pyfunction!(to_rotvec_py, m)?)?;
    m.add_function(wrap_pyfunction!(from_rotvec, m)?)?;
    Ok(())
}
