//! The unified 14-D action space: native actions and states to end-effector-frame step deltas
//! and absolute poses, and predicted unified actions back to native commands.
//!
//! Per arm `[dx, dy, dz, rx, ry, rz, g]`: the step from the current end-effector pose (the
//! state at t) to the commanded one, in the end-effector frame, rotation as a rotation vector,
//! gripper in [0 open, 1 closed]. Single-arm sources fill the right half; the mask marks the
//! dims that carry data. One unified action per native action (T' = T).

use crate::error::{CodecError, Result};
use crate::spec::{Resolved, ResolvedAction, ResolvedArm, ResolvedState, Slice};
use abot_kinematics::parallel::map_chunked;
use abot_kinematics::rotation::{
    add3, quat_conj, quat_mul, quat_rotate, quat_to_matrix, quat_to_rotvec_unit, rotvec_to_quat,
    sub3, Quat, Repr, Vec3,
};
use abot_kinematics::urdf::Pose;
use abot_kinematics::Frame;

fn at(v: &[f64], s: Slice) -> &[f64] {
    &v[s[0]..s[1]]
}

fn vec3(v: &[f64]) -> Vec3 {
    [v[0], v[1], v[2]]
}

fn item(arg: &'static str, t: usize, what: &str, e: impl std::fmt::Display) -> CodecError {
    CodecError::Value {
        arg,
        message: format!("{arg}[{t}] ({what}): {e}"),
    }
}

fn check_rows(arg: &'static str, x: &[f64], dim: usize) -> Result<usize> {
    if dim == 0 || !x.len().is_multiple_of(dim) {
        return Err(CodecError::Shape {
            arg,
            message: format!("{} values do not split into rows of {dim}", x.len()),
        });
    }
    if let Some(i) = crate::first_non_finite(x) {
        return Err(CodecError::Value {
            arg,
            message: format!("{arg}[{}, {}] is {}", i / dim, i % dim, x[i]),
        });
    }
    Ok(x.len() / dim)
}

/// Rows of `x` (named, of width `dim`), checked to match the `states` rows one for one.
fn paired_rows(
    (arg, x, dim): (&'static str, &[f64], usize),
    states: &[f64],
    sd: usize,
) -> Result<usize> {
    let n = check_rows(arg, x, dim)?;
    let ns = check_rows("states", states, sd)?;
    if n != ns {
        return Err(CodecError::Shape {
            arg: "states",
            message: format!("{ns} rows but {arg} has {n}; one state per action"),
        });
    }
    Ok(n)
}

/// The end-effector pose (position, unit quaternion) an arm's state row describes.
#[allow(clippy::inline_always)] // as arm_delta: a call would pass its pose through the stack
#[inline(always)]
fn state_pose(arm: &ResolvedArm, row: &[f64], t: usize) -> Result<(Vec3, Quat)> {
    match &arm.state {
        ResolvedState::Pose { position, rotation } => {
            let q = match rotation {
                Ok((s, repr)) => repr
                    .to_quat(at(row, *s))
                    .map_err(|e| item("states", t, "rotation", e))?,
                Err(fixed) => rotvec_to_quat(*fixed),
            };
            Ok((vec3(at(row, *position)), q))
        }
        ResolvedState::Joints { indices, chain } => fk(chain, at(row, *indices)),
    }
}

fn fk(chain: &abot_kinematics::Chain, q: &[f64]) -> Result<(Vec3, Quat)> {
    let (p, quat) = chain.fk_pos_quat(q, 1)?;
    Ok((vec3(&p), [quat[0], quat[1], quat[2], quat[3]]))
}

fn gripper_to_unit(raw: f64, open: f64, closed: f64) -> f64 {
    (raw - open) / (closed - open)
}

/// Absolute end-effector poses `[x, y, z, rx, ry, rz, g]` per arm in the base frame,
/// `t·14` values for `t` state rows. Dims without data are 0.
pub fn unified_state(states: &[f64], spec: &Resolved) -> Result<Vec<f64>> {
    let n = check_rows("states", states, spec.spec.state_dim)?;
    let mut out = vec![0.0; n * 14];
    for (t, row) in states.chunks_exact(spec.spec.state_dim).enumerate() {
        for arm in &spec.arms {
            let (p, q) = state_pose(arm, row, t)?;
            let o = &mut out[t * 14 + arm.side.offset()..][..7];
            o[..3].copy_from_slice(&p);
            o[3..6].copy_from_slice(&quat_to_rotvec_unit(q));
            if let Some(g) = arm.gripper.as_ref().and_then(|g| {
                let (open, closed) = g.state_range();
                g.state.map(|s| gripper_to_unit(row[s], open, closed))
            }) {
                o[6] = g;
            }
        }
    }
    Ok(out)
}

/// The (14,) mask of the dims that carry data.
#[must_use]
pub fn mask(spec: &Resolved) -> [bool; 14] {
    let mut m = [false; 14];
    for arm in &spec.arms {
        let o = arm.side.offset();
        m[o..o + 6].fill(true);
        m[o + 6] = arm.gripper.is_some();
    }
    m
}

/// Rows converted together: their relative rotations go to rotation vectors in one tight loop
/// after the rest of each row is done.
const BLOCK: usize = 32;

/// Native actions (`t·action_dim`) and states (`t·state_dim`) to unified actions (`t·14`).
pub fn to_unified(
    actions: &[f64],
    states: &[f64],
    spec: &Resolved,
) -> Result<(Vec<f64>, [bool; 14])> {
    let (ad, sd) = (spec.spec.action_dim, spec.spec.state_dim);
    let n = paired_rows(("actions", actions, ad), states, sd)?;
    // Each row ends in a chain of a square root, two divisions and a polynomial (the rotation
    // vector). Inside the row loop that chain stalls the next row; run separately over a block
    // the chains of consecutive rows overlap. Blocks go to the pool 8 at a time (256 rows, at
    // ≈ 35 ns a row worth splitting already for a 1,000-step trajectory); the last block is
    // padded and cut off after.
    let blocks = n.div_ceil(BLOCK);
    let mut out = map_chunked(blocks, 14 * BLOCK, 8, |b, part| {
        let first = b * BLOCK;
        let rows = BLOCK.min(n - first);
        let row = |t: usize| {
            (
                &actions[t * ad..(t + 1) * ad],
                &states[t * sd..(t + 1) * sd],
            )
        };
        for arm in &spec.arms {
            let o = arm.side.offset();
            let mut rel = [[0.0; 4]; BLOCK];
            for (k, (q, out)) in rel
                .iter_mut()
                .zip(part.chunks_exact_mut(14))
                .take(rows)
                .enumerate()
            {
                let t = first + k;
                let (a, s) = row(t);
                let (dp, dq) = match arm_delta(arm, a, s, t) {
                    Ok(step) => step,
                    Err(e) => {
                        // The arms go one after the other: an earlier row may still fail for
                        // a later arm, and the first failing row is the one to report.
                        for t in first..t {
                            let (a, s) = row(t);
                            for arm in &spec.arms {
                                arm_delta(arm, a, s, t)?;
                            }
                        }
                        return Err(e);
                    }
                };
                out[o..o + 3].copy_from_slice(&dp);
                *q = dq;
                if let Some(g) = &arm.gripper {
                    out[o + 6] = gripper_to_unit(a[g.action], g.open, g.closed);
                }
            }
            for (out, q) in part.chunks_exact_mut(14).zip(&rel[..rows]) {
                out[o + 3..o + 6].copy_from_slice(&quat_to_rotvec_unit(*q));
            }
        }
        Ok(())
    })
    .map_err(|(_, e): (usize, CodecError)| e)?;
    out.truncate(n * 14);
    Ok((out, mask(spec)))
}

/// The step one arm's action commands: the end-effector-frame translation and the rotation
/// from the current orientation to the commanded one, as a unit quaternion.
///
/// Written as straight-line code with no closures: a call that is not inlined passes its
/// vectors through the stack as scalar stores read back as vector loads, and those
/// store-forwarding stalls cost more than this arithmetic.
#[allow(clippy::inline_always)] // measured: see the doc comment
#[inline(always)]
fn arm_delta(arm: &ResolvedArm, a: &[f64], s: &[f64], t: usize) -> Result<(Vec3, Quat)> {
    let (p, q) = state_pose(arm, s, t)?;
    let inv = quat_conj(q);
    let (target_p, target_q) = match &arm.action {
        ResolvedAction::Absolute { position, rotation } => {
            let target_q = match rotation {
                Some((sl, repr)) => repr
                    .to_quat(at(a, *sl))
                    .map_err(|e| item("actions", t, "rotation", e))?,
                None => q,
            };
            (vec3(at(a, *position)), target_q)
        }
        ResolvedAction::Joints { indices } => {
            // Validation pairs joint actions with a joint state.
            let ResolvedState::Joints { chain, .. } = &arm.state else {
                return Err(CodecError::Value {
                    arg: "spec",
                    message: "joint actions need a joint state".into(),
                });
            };
            fk(chain, at(a, *indices))?
        }
        ResolvedAction::Delta {
            frame,
            position,
            rotation,
            position_scale,
            rotation_scale,
        } => {
            let dp = vec3(at(a, *position)).map(|v| v * position_scale);
            let dq = match rotation {
                Some((sl, Repr::Rotvec)) => {
                    let r = vec3(at(a, *sl)).map(|v| v * rotation_scale);
                    Repr::Rotvec.to_quat(&r)
                }
                Some((sl, repr)) => repr.to_quat(at(a, *sl)),
                None => Ok([0.0, 0.0, 0.0, 1.0]),
            }
            .map_err(|e| item("actions", t, "rotation", e))?;
            // A base-frame step R seen from the end effector is q⁻¹ R q.
            return Ok(match frame {
                Frame::Ee => (dp, dq),
                Frame::Base => (quat_rotate(inv, dp), quat_mul(quat_mul(inv, dq), q)),
            });
        }
    };
    Ok((quat_rotate(inv, sub3(target_p, p)), quat_mul(inv, target_q)))
}

/// Unified actions (`t·14`) back to native actions (`t·action_dim`) given the states the
/// robot was in: what a deployed policy sends. Ignored action indices are 0; quaternions come
/// out with w ≥ 0; joint targets come from inverse kinematics seeded at the state's joints
/// (for an arm with more than 6 joints, the solution nearest that seed).
pub fn from_unified(unified: &[f64], states: &[f64], spec: &Resolved) -> Result<Vec<f64>> {
    let (ad, sd) = (spec.spec.action_dim, spec.spec.state_dim);
    let n = paired_rows(("unified", unified, 14), states, sd)?;
    let mut out = vec![0.0; n * ad];
    for t in 0..n {
        let s = &states[t * sd..(t + 1) * sd];
        let a = &mut out[t * ad..(t + 1) * ad];
        for arm in &spec.arms {
            let u = &unified[t * 14 + arm.side.offset()..][..7];
            let (dp, dr) = (vec3(&u[..3]), vec3(&u[3..6]));
            let (p, q) = state_pose(arm, s, t)?;
            match &arm.action {
                ResolvedAction::Absolute { position, rotation } => {
                    a[position[0]..position[1]].copy_from_slice(&add3(p, quat_rotate(q, dp)));
                    if let Some((sl, repr)) = rotation {
                        write(*repr, quat_mul(q, rotvec_to_quat(dr)), &mut a[sl[0]..sl[1]]);
                    }
                }
                ResolvedAction::Delta {
                    frame,
                    position,
                    rotation,
                    position_scale,
                    rotation_scale,
                } => {
                    let (dp, dr) = match frame {
                        Frame::Ee => (dp, dr),
                        Frame::Base => (quat_rotate(q, dp), quat_rotate(q, dr)),
                    };
                    a[position[0]..position[1]].copy_from_slice(&dp.map(|v| v / position_scale));
                    if let Some((sl, repr)) = rotation {
                        let out = &mut a[sl[0]..sl[1]];
                        write(*repr, rotvec_to_quat(dr), out);
                        for v in out {
                            *v /= rotation_scale;
                        }
                    }
                }
                ResolvedAction::Joints { indices } => {
                    // Validation pairs joint actions with a joint state.
                    let ResolvedState::Joints { indices: si, chain } = &arm.state else {
                        return Err(CodecError::Value {
                            arg: "spec",
                            message: "joint actions need a joint state".into(),
                        });
                    };
                    let target = Pose {
                        r: quat_to_matrix(quat_mul(q, rotvec_to_quat(dr))),
                        p: add3(p, quat_rotate(q, dp)),
                    };
                    let joints = chain.ik(&target, at(s, *si)).ok_or_else(|| CodecError::Value {
                        arg: "unified",
                        message: format!("unified[{t}]: inverse kinematics found no joint values for this pose (out of reach?)"),
                    })?;
                    a[indices[0]..indices[1]].copy_from_slice(&joints);
                }
            }
            if let Some(g) = &arm.gripper {
                a[g.action] = g.open + u[6] * (g.closed - g.open);
            }
        }
    }
    Ok(out)
}

fn write(repr: Repr, q: Quat, out: &mut [f64]) {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let q = abot_kinematics::rotation::quat_canonical(q.map(|v| v / n));
    repr.write_quat(q, out);
}
