//! `abot_core.kinematics`: pose deltas and forward kinematics.

use crate::array::{fmt_shape, join, output, Input};
use crate::error::{to_py, AbotError};
use crate::rotation::{parse_repr, tail};
use abot_kinematics::{pose, Chain as CoreChain, Frame, Mode, Urdf};
use pyo3::prelude::*;
use pyo3::types::PyString;
use std::path::PathBuf;

fn core<T>(r: abot_kinematics::Result<T>, shapes: &[(&'static str, &[usize])]) -> PyResult<T> {
    r.map_err(|e| to_py(e, shapes))
}

fn same_lead(a: &Input<'_>, la: &[usize], b: &Input<'_>, lb: &[usize]) -> PyResult<()> {
    if la == lb {
        return Ok(());
    }
    Err(AbotError::new_err(format!(
        "{} has leading shape {} but {} has {}; they must match",
        b.name,
        fmt_shape(lb),
        a.name,
        fmt_shape(la)
    )))
}

/// Deltas (..., T-1, 6) along trajectories of positions ``pos`` (..., T, 3) and rotations
/// ``rot`` (..., T, k) given in ``repr`` (see :func:`abot_core.rotation.to_rotvec`).
///
/// Raises:
///     AbotError: mismatched leading shapes, T = 0, NaN/inf, invalid rotations, unknown options.
#[pyfunction]
#[pyo3(signature = (pos, rot, *, repr, frame = "ee", mode = "step"))]
pub fn delta_eef<'py>(
    py: Python<'py>,
    pos: &Bound<'py, PyAny>,
    rot: &Bound<'py, PyAny>,
    repr: &str,
    frame: &str,
    mode: &str,
) -> PyResult<Bound<'py, PyAny>> {
    let repr = parse_repr(repr)?;
    let frame = core(Frame::parse("frame", frame), &[])?;
    let mode = core(Mode::parse(mode), &[])?;
    let (pos, rot) = (Input::extract("pos", pos)?, Input::extract("rot", rot)?);
    let lp = pos.lead(&[3], "positions")?;
    let lr = rot.lead(&tail(repr), "rotations")?;
    same_lead(&pos, &lp, &rot, &lr)?;
    let Some((&t, batch_shape)) = lp.split_last() else {
        return Err(AbotError::new_err(
            "pos: expected shape (..., T, 3), got (3,)",
        ));
    };
    let batch: usize = batch_shape.iter().product();
    let (p, r) = (pos.values()?, rot.values()?);
    let out = py.detach(|| pose::delta_eef(&p, &r, batch, t, repr, frame, mode));
    let out = core(out, &[("pos", &lp), ("rot", &lr)])?;
    output(
        py,
        out,
        &join(batch_shape, &[t.saturating_sub(1), 6]),
        pos.is_f32() && rot.is_f32(),
    )
}

/// The inverse of :func:`delta_eef`: poses from start poses ``pos0`` (..., 3), ``rot0``
/// (..., k) and ``deltas`` (..., N, 6). Returns positions (..., N+1, 3) and rotation vectors
/// (..., N+1, 3), the start pose included.
#[pyfunction]
#[pyo3(signature = (pos0, rot0, deltas, *, repr, frame = "ee", mode = "step"))]
#[allow(clippy::too_many_arguments)]
pub fn integrate_deltas<'py>(
    py: Python<'py>,
    pos0: &Bound<'py, PyAny>,
    rot0: &Bound<'py, PyAny>,
    deltas: &Bound<'py, PyAny>,
    repr: &str,
    frame: &str,
    mode: &str,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let repr = parse_repr(repr)?;
    let frame = core(Frame::parse("frame", frame), &[])?;
    let mode = core(Mode::parse(mode), &[])?;
    let (pos0, rot0, deltas) = (
        Input::extract("pos0", pos0)?,
        Input::extract("rot0", rot0)?,
        Input::extract("deltas", deltas)?,
    );
    let lp = pos0.lead(&[3], "positions")?;
    let lr = rot0.lead(&tail(repr), "rotations")?;
    same_lead(&pos0, &lp, &rot0, &lr)?;
    let ld = deltas.lead(&[6], "deltas")?;
    let Some((&n, ld_batch)) = ld.split_last() else {
        return Err(AbotError::new_err(
            "deltas: expected shape (..., N, 6), got (6,)",
        ));
    };
    same_lead(&pos0, &lp, &deltas, ld_batch)?;
    let batch: usize = lp.iter().product();
    let (p, r, d) = (pos0.values()?, rot0.values()?, deltas.values()?);
    let out = py.detach(|| pose::integrate_deltas(&p, &r, &d, batch, n, repr, frame, mode));
    let (pos, rv) = core(out, &[("pos0", &lp), ("rot0", &lr), ("deltas", &ld)])?;
    let shape = join(&lp, &[n + 1, 3]);
    let f32 = pos0.is_f32() && rot0.is_f32() && deltas.is_f32();
    Ok((output(py, pos, &shape, f32)?, output(py, rv, &shape, f32)?))
}

/// Re-expresses step deltas (..., 6) from frame ``src`` in frame ``dst``, given per delta
/// the orientation ``rot`` (..., k) of the pose it starts from: base → ee is
/// (R_tᵀ Δp, R_tᵀ Δr). For sources whose actions are base-frame deltas (OSC arms).
#[pyfunction]
#[pyo3(signature = (deltas, rot, *, repr, src = "base", dst = "ee"))]
pub fn rebase_deltas<'py>(
    py: Python<'py>,
    deltas: &Bound<'py, PyAny>,
    rot: &Bound<'py, PyAny>,
    repr: &str,
    src: &str,
    dst: &str,
) -> PyResult<Bound<'py, PyAny>> {
    let repr = parse_repr(repr)?;
    let src = core(Frame::parse("src", src), &[])?;
    let dst = core(Frame::parse("dst", dst), &[])?;
    let (deltas, rot) = (
        Input::extract("deltas", deltas)?,
        Input::extract("rot", rot)?,
    );
    let ld = deltas.lead(&[6], "deltas")?;
    let lr = rot.lead(&tail(repr), "rotations")?;
    same_lead(&deltas, &ld, &rot, &lr)?;
    let (d, r) = (deltas.values()?, rot.values()?);
    let out = py.detach(|| pose::rebase_deltas(&d, &r, repr, src, dst));
    let out = core(out, &[("deltas", &ld), ("rot", &lr)])?;
    output(py, out, &join(&ld, &[6]), deltas.is_f32() && rot.is_f32())
}

/// A serial chain of URDF joints from a base link to a tip link.
#[pyclass(frozen, module = "abot_core.kinematics")]
pub struct Chain {
    inner: CoreChain,
}

#[pymethods]
impl Chain {
    /// Reads a URDF file (or XML text: a string starting with '<') and builds the chain.
    ///
    /// Revolute, continuous (one angle, not cos/sin), prismatic and fixed joints; joint origin
    /// xyz/rpy and axis. ``tcp=(xyz, rpy)`` adds a fixed tool offset after the tip link.
    ///
    /// Raises:
    ///     UrdfError: unreadable or malformed file (naming file, element and line), unknown or
    ///         unconnected links, floating/planar/mimic joints on the path.
    #[staticmethod]
    #[pyo3(signature = (path_or_xml, base_link, tip_link, tcp = None))]
    fn from_urdf(
        py: Python<'_>,
        path_or_xml: &Bound<'_, PyAny>,
        base_link: &str,
        tip_link: &str,
        tcp: Option<(Vec<f64>, Vec<f64>)>,
    ) -> PyResult<Self> {
        let tcp = match tcp {
            None => None,
            Some((xyz, rpy)) => {
                let (Ok(xyz), Ok(rpy)) = (<[f64; 3]>::try_from(xyz), <[f64; 3]>::try_from(rpy))
                else {
                    return Err(AbotError::new_err(
                        "tcp: expected (xyz, rpy) with three numbers each",
                    ));
                };
                Some((xyz, rpy))
            }
        };
        let urdf = if let Ok(s) = path_or_xml.cast::<PyString>() {
            let s = s.to_str()?;
            if s.trim_start_matches('\u{feff}')
                .trim_start()
                .starts_with('<')
            {
                core(
                    Urdf::parse(s.trim_start_matches('\u{feff}'), "<string>"),
                    &[],
                )?
            } else {
                core(py.detach(|| Urdf::from_file(std::path::Path::new(s))), &[])?
            }
        } else {
            let path: PathBuf = path_or_xml.extract().map_err(|_| {
                crate::error::type_error(
                    "path_or_xml",
                    "expected a path (str or os.PathLike) or URDF XML text",
                )
            })?;
            core(py.detach(|| Urdf::from_file(&path)), &[])?
        };
        Ok(Self {
            inner: core(CoreChain::new(&urdf, base_link, tip_link, tcp), &[])?,
        })
    }

    /// Number of movable joints.
    #[getter]
    fn dof(&self) -> usize {
        self.inner.dof()
    }

    /// Movable joints, base to tip: the order of a joint vector.
    #[getter]
    fn joint_names(&self) -> Vec<String> {
        self.inner.joint_names.clone()
    }

    /// (dof, 2) [lower, upper]; continuous joints are [-inf, inf].
    #[getter]
    fn limits<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let flat = self
            .inner
            .limits
            .iter()
            .flat_map(|&(lo, hi)| [lo, hi])
            .collect();
        output(py, flat, &[self.inner.dof(), 2], false)
    }

    /// The base link's name.
    #[getter]
    fn base_link(&self) -> &str {
        &self.inner.base_link
    }

    /// The tip link's name.
    #[getter]
    fn tip_link(&self) -> &str {
        &self.inner.tip_link
    }

    /// Tip poses (..., 4, 4) in the base frame for joint vectors ``q`` (..., dof).
    /// Large batches run on all cores without the GIL.
    ///
    /// Raises:
    ///     AbotError: last dim not dof, NaN/inf (naming the first bad configuration).
    fn fk<'py>(&self, py: Python<'py>, q: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let (q, lead, n) = self.joints(q)?;
        let values = q.values()?;
        let out = core(py.detach(|| self.inner.fk(&values, n)), &[("q", &lead)])?;
        output(py, out, &join(&lead, &[4, 4]), q.is_f32())
    }

    /// Tip positions (..., 3) and unit quaternions (..., 4) [x, y, z, w], w >= 0.
    fn fk_pos_quat<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let (q, lead, n) = self.joints(q)?;
        let values = q.values()?;
        let (pos, quat) = core(
            py.detach(|| self.inner.fk_pos_quat(&values, n)),
            &[("q", &lead)],
        )?;
        Ok((
            output(py, pos, &join(&lead, &[3]), q.is_f32())?,
            output(py, quat, &join(&lead, &[4]), q.is_f32())?,
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "Chain(base_link={:?}, tip_link={:?}, dof={}, joints={:?})",
            self.inner.base_link,
            self.inner.tip_link,
            self.inner.dof(),
            self.inner.joint_names
        )
    }
}

impl Chain {
    fn joints<'py>(&self, q: &Bound<'py, PyAny>) -> PyResult<(Input<'py>, Vec<usize>, usize)> {
        let q = Input::extract("q", q)?;
        let d = self.inner.dof();
        let shape = q.shape().to_vec();
        match shape.split_last() {
            Some((&last, lead)) if last == d => {
                let n = lead.iter().product();
                Ok((q, lead.to_vec(), n))
            }
            _ => Err(AbotError::new_err(format!(
                "q: expected shape (..., {d}) for the {d} joints {:?}, got {}",
                self.inner.joint_names,
                fmt_shape(&shape)
            ))),
        }
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(delta_eef, m)?)?;
    m.add_function(wrap_pyfunction!(integrate_deltas, m)?)?;
    m.add_function(wrap_pyfunction!(rebase_deltas, m)?)?;
    m.add_class::<Chain>()?;
    Ok(())
}
