//! End-effector pose deltas: `delta_eef`, their integration, and re-expressing deltas in
//! another frame.
//!
//! Step deltas in the end-effector frame: `Δp_t = R_tᵀ (p_{t+1} − p_t)`, `ΔR_t = R_tᵀ R_{t+1}`;
//! in the base frame: `Δp_t = p_{t+1} − p_t`, `ΔR_t = R_{t+1} R_tᵀ`. Chunk mode takes every
//! delta relative to the first pose of the trajectory instead of the previous one.
//! A delta is `[Δp (3), Δrotvec (3)]`.

use crate::error::{Fault, KinError, Result};
use crate::parallel::map_items;
use crate::rotation::{
    add3, item_err, quat_conj, quat_mul, quat_rotate, quat_to_rotvec_unit, sub3, to_quats, Quat,
    Repr, Vec3,
};

/// The frame deltas are expressed in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    /// The end-effector frame of the earlier pose (`"ee"`).
    Ee,
    /// The robot's base frame (`"base"`).
    Base,
}

impl Frame {
    /// Parses `"ee"` or `"base"`; `arg` names the argument in the error.
    pub fn parse(arg: &'static str, s: &str) -> Result<Self> {
        match s {
            "ee" => Ok(Self::Ee),
            "base" => Ok(Self::Base),
            _ => Err(KinError::UnknownOption {
                arg,
                value: s.to_owned(),
                expected: "'ee' or 'base'",
            }),
        }
    }
}

/// What each delta is relative to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The previous pose (`"step"`).
    Step,
    /// The first pose of the trajectory (`"chunk"`).
    Chunk,
}

impl Mode {
    /// Parses `"step"` or `"chunk"`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "step" => Ok(Self::Step),
            "chunk" => Ok(Self::Chunk),
            _ => Err(KinError::UnknownOption {
                arg: "mode",
                value: s.to_owned(),
                expected: "'step' or 'chunk'",
            }),
        }
    }
}

fn check_len(arg: &'static str, x: &[f64], want: usize, what: &str) -> Result<()> {
    if x.len() == want {
        Ok(())
    } else {
        Err(KinError::shape(
            arg,
            format!("expected {want} values ({what}), got {}", x.len()),
        ))
    }
}

/// First item of `x` (items of `width` values) holding a NaN or an infinity.
fn check_finite_items(arg: &'static str, x: &[f64], width: usize) -> Result<()> {
    match x.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(at) => Err(KinError::Item {
            arg,
            index: at / width,
            fault: Fault::NonFinite {
                component: at % width,
                value: x[at],
            },
        }),
    }
}

#[inline]
fn quat_at(q: &[f64], i: usize) -> Quat {
    [q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3]]
}

#[inline]
fn vec_at(p: &[f64], i: usize) -> Vec3 {
    [p[3 * i], p[3 * i + 1], p[3 * i + 2]]
}

/// Pose deltas along `batch` trajectories of `t` poses each.
///
/// `pos` holds `batch·t·3` values, `rot` `batch·t·repr.width()`. Returns `batch·(t−1)·6` values.
pub fn delta_eef(
    pos: &[f64],
    rot: &[f64],
    batch: usize,
    t: usize,
    repr: Repr,
    frame: Frame,
    mode: Mode,
) -> Result<Vec<f64>> {
    if t == 0 {
        return Err(KinError::shape(
            "pos",
            "a trajectory needs at least one pose (T >= 1)",
        ));
    }
    check_len("pos", pos, batch * t * 3, "batch x T x 3")?;
    check_len(
        "rot",
        rot,
        batch * t * repr.width(),
        "batch x T x rotation width",
    )?;
    check_finite_items("pos", pos, 3)?;
    let steps = t - 1;
    let w = repr.width();
    // Quaternions and rotation vectors convert in a few ns: convert both ends of each pair on
    // the fly. Costlier representations are converted once into a buffer first.
    let (q, qw, qrepr) = match repr {
        Repr::QuatXyzw | Repr::QuatWxyz | Repr::Rotvec if steps > 0 => {
            (std::borrow::Cow::Borrowed(rot), w, repr)
        }
        _ => (
            std::borrow::Cow::Owned(to_quats("rot", rot, repr)?),
            4,
            Repr::QuatXyzw,
        ),
    };
    let read = |i: usize| qrepr.to_quat(&q[i * qw..(i + 1) * qw]).map_err(|f| (i, f));
    map_items(batch * steps, 6, |k, o| {
        let (b, i) = (k / steps, k % steps);
        let a = match mode {
            Mode::Step => b * t + i,
            Mode::Chunk => b * t,
        };
        let c = b * t + i + 1;
        let (qa, qc) = (read(a)?, read(c)?);
        let dp = sub3(vec_at(pos, c), vec_at(pos, a));
        let (dp, dq) = match frame {
            Frame::Ee => (quat_rotate(quat_conj(qa), dp), quat_mul(quat_conj(qa), qc)),
            Frame::Base => (dp, quat_mul(qc, quat_conj(qa))),
        };
        o[..3].copy_from_slice(&dp);
        o[3..].copy_from_slice(&quat_to_rotvec_unit(dq));
        Ok(())
    })
    // The first failing pair holds the first bad rotation: the pairs before it checked all
    // rotations up to its start.
    .map_err(|(_, (index, fault))| KinError::Item {
        arg: "rot",
        index,
        fault,
    })
}

/// Rebuilds `batch` trajectories of `n + 1` poses from start poses and `n` deltas each.
///
/// The inverse of [`delta_eef`] with the same `frame` and `mode`. Returns positions
/// (`batch·(n+1)·3`) and rotation vectors (`batch·(n+1)·3`).
#[allow(clippy::too_many_arguments)] // the seven inputs of the Python signature, plus the batch shape
pub fn integrate_deltas(
    pos0: &[f64],
    rot0: &[f64],
    deltas: &[f64],
    batch: usize,
    n: usize,
    repr: Repr,
    frame: Frame,
    mode: Mode,
) -> Result<(Vec<f64>, Vec<f64>)> {
    check_len("pos0", pos0, batch * 3, "batch x 3")?;
    check_len("rot0", rot0, batch * repr.width(), "batch x rotation width")?;
    check_len("deltas", deltas, batch * n * 6, "batch x N x 6")?;
    check_finite_items("pos0", pos0, 3)?;
    check_finite_items("deltas", deltas, 6)?;
    let q0 = to_quats("rot0", rot0, repr)?;
    let poses = map_items(batch, (n + 1) * 6, |b, o| {
        let (p_start, q_start) = (vec_at(pos0, b), quat_at(&q0, b));
        let (mut p, mut q) = (p_start, q_start);
        o[..3].copy_from_slice(&p);
        o[3..6].copy_from_slice(&quat_to_rotvec_unit(q));
        for i in 0..n {
            let d = &deltas[(b * n + i) * 6..(b * n + i + 1) * 6];
            let dp = [d[0], d[1], d[2]];
            // Finite was checked above; the rotation vector must also have a finite norm.
            let dq = Repr::Rotvec.to_quat(&d[3..6]).map_err(|f| (b * n + i, f))?;
            (p, q) = match (frame, mode) {
                (Frame::Ee, Mode::Step) => (add3(p, quat_rotate(q, dp)), quat_mul(q, dq)),
                (Frame::Base, Mode::Step) => (add3(p, dp), quat_mul(dq, q)),
                (Frame::Ee, Mode::Chunk) => (
                    add3(p_start, quat_rotate(q_start, dp)),
                    quat_mul(q_start, dq),
                ),
                (Frame::Base, Mode::Chunk) => (add3(p_start, dp), quat_mul(dq, q_start)),
            };
            // Re-normalising keeps round-off from compounding over long trajectories.
            let inv = 1.0 / (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
            q = q.map(|v| v * inv);
            let at = (i + 1) * 6;
            o[at..at + 3].copy_from_slice(&p);
            o[at + 3..at + 6].copy_from_slice(&quat_to_rotvec_unit(q));
        }
        Ok(())
    })
    .map_err(
        |(_, (index, fault)): (usize, (usize, Fault))| KinError::Item {
            arg: "deltas",
            index,
            fault,
        },
    )?;
    let (mut pos, mut rv) = (
        Vec::with_capacity(poses.len() / 2),
        Vec::with_capacity(poses.len() / 2),
    );
    for pose in poses.chunks_exact(6) {
        pos.extend_from_slice(&pose[..3]);
        rv.extend_from_slice(&pose[3..]);
    }
    Ok((pos, rv))
}

/// Re-expresses step deltas from frame `src` in frame `dst`.
///
/// `rot` holds, per delta, the orientation of the pose the delta starts from (`R_t`); with it a
/// base-frame delta `(Δp, Δr)` becomes `(R_tᵀ Δp, R_tᵀ Δr)` in the end-effector frame, since
/// `R_tᵀ ΔR R_t` rotates the axis of `ΔR` by `R_tᵀ` and keeps its angle.
pub fn rebase_deltas(
    deltas: &[f64],
    rot: &[f64],
    repr: Repr,
    src: Frame,
    dst: Frame,
) -> Result<Vec<f64>> {
    if !deltas.len().is_multiple_of(6) {
        return Err(KinError::shape(
            "deltas",
            format!("{} values do not split into deltas of 6", deltas.len()),
        ));
    }
    let n = deltas.len() / 6;
    check_len("rot", rot, n * repr.width(), "one rotation per delta")?;
    check_finite_items("deltas", deltas, 6)?;
    let q = to_quats("rot", rot, repr)?;
    map_items(n, 6, |i, o| {
        let d = &deltas[6 * i..6 * i + 6];
        let qi = quat_at(&q, i);
        let r = match (src, dst) {
            (Frame::Base, Frame::Ee) => quat_conj(qi),
            (Frame::Ee, Frame::Base) => qi,
            _ => [0.0, 0.0, 0.0, 1.0],
        };
        o[..3].copy_from_slice(&quat_rotate(r, [d[0], d[1], d[2]]));
        o[3..].copy_from_slice(&quat_rotate(r, [d[3], d[4], d[5]]));
        Ok::<(), Fault>(())
    })
    .map_err(item_err("deltas"))
}
