//! The unified 14-D action space: native actions and states to end-effector-frame step deltas
//! and absolute poses, and predicted unified actions back to native commands.
//!
//! Per arm `[dx, dy, dz, rx, ry, rz, g]`: the step from the current end-effector pose (the
//! state at t) to the commanded one, in the end-effector frame, rotation as a rotation vector,
//! gripper in [0 open, 1 closed]. Single-arm sources fill the right half; the mask marks the
//! dims that carry data. One unified action per native action (T' = T).

use crate::error::{CodecError, Result};
use crate::layout::{ARM_DIM, GRIPPER, POS, ROT, UNIFIED_DIM};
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

/// The end-effector pose an arm's state row describes: position, quaternion and the
/// quaternion's squared norm. Without `RAW` the quaternion is a unit one and the norm 1; with
/// it a quaternion may come back as [`quat_in`] leaves it.
#[allow(clippy::inline_always)] // as arm_step: a call would pass its pose through the stack
#[inline(always)]
fn state_pose<const RAW: bool>(
    arm: &ResolvedArm,
    row: &[f64],
    t: usize,
) -> Result<(Vec3, Quat, f64)> {
    match &arm.state {
        ResolvedState::Pose { position, rotation } => {
            let (q, n2) = match rotation {
                Ok((s, repr)) => if RAW {
                    quat_in(*repr, at(row, *s))
                } else {
                    repr.to_quat(at(row, *s)).map(|q| (q, 1.0))
                }
                .map_err(|e| item("states", t, "rotation", e))?,
                Err(fixed) => (rotvec_to_quat(*fixed), 1.0),
            };
            Ok((vec3(at(row, *position)), q, n2))
        }
        ResolvedState::Joints { indices, chain } => {
            let (p, q) = fk(chain, at(row, *indices))?;
            Ok((p, q, 1.0))
        }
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
    let mut out = vec![0.0; n * UNIFIED_DIM];
    for (t, row) in states.chunks_exact(spec.spec.state_dim).enumerate() {
        for arm in &spec.arms {
            let (p, q, _) = state_pose::<false>(arm, row, t)?;
            let o = &mut out[t * UNIFIED_DIM + arm.side.offset()..][..ARM_DIM];
            o[POS..POS + 3].copy_from_slice(&p);
            o[ROT..ROT + 3].copy_from_slice(&quat_to_rotvec_unit(q));
            if let Some(g) = arm.gripper.as_ref().and_then(|g| {
                let (open, closed) = g.state_range();
                g.state.map(|s| gripper_to_unit(row[s], open, closed))
            }) {
                o[GRIPPER] = g;
            }
        }
    }
    Ok(out)
}

/// The (14,) mask of the dims that carry data.
#[must_use]
pub fn mask(spec: &Resolved) -> [bool; UNIFIED_DIM] {
    let mut m = [false; UNIFIED_DIM];
    for arm in &spec.arms {
        let o = arm.side.offset();
        m[o + POS..o + ROT + 3].fill(true);
        m[o + GRIPPER] = arm.gripper.is_some();
    }
    m
}

/// Rows converted together, one arm at a time: a scalar pass reads each row into columns
/// ([`Columns`]), then one branch-free pass over the columns does the quaternion algebra and
/// the rotation vectors, which the compiler vectorises across rows.
const BLOCK: usize = 32;

/// One arm's rows of a block as columns: the state orientation `q`, a translation `v` and an
/// orientation `r` (see [`arm_step`]), which the column pass turns into the step as [`Step`]
/// says. It normalises `q` and `r` by multiplying them by `1/√nq` and `1/√nr`; a quaternion
/// that is already a unit one has norm 1 there, and multiplying by 1 leaves it as it was.
struct Columns {
    q: [[f64; BLOCK]; 4],
    nq: [f64; BLOCK],
    r: [[f64; BLOCK]; 4],
    nr: [f64; BLOCK],
    v: [[f64; BLOCK]; 3],
    /// The raw gripper command.
    g: [f64; BLOCK],
}

/// Native actions (`t·action_dim`) and states (`t·state_dim`) to unified actions (`t·14`).
pub fn to_unified(
    actions: &[f64],
    states: &[f64],
    spec: &Resolved,
) -> Result<(Vec<f64>, [bool; UNIFIED_DIM])> {
    let (ad, sd) = (spec.spec.action_dim, spec.spec.state_dim);
    let n = paired_rows(("actions", actions, ad), states, sd)?;
    // Blocks go to the pool 32 at a time (1,024 rows), so it starts at 64 blocks (2,017 rows
    // and up). At 1,000 rows, 8 at a time gave 38-45 µs against 33 µs on one thread
    // (2026-12-17): the hand-off costs about what a row pass of ≈ 31 ns saves. The last block
    // is padded and cut off after.
    let blocks = n.div_ceil(BLOCK);
    let mut out = map_chunked(blocks, UNIFIED_DIM * BLOCK, 32, |b, part| {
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
            // Padding rows stay the identity, which the column pass handles like any other.
            let mut c = Columns {
                q: [[0.0; BLOCK], [0.0; BLOCK], [0.0; BLOCK], [1.0; BLOCK]],
                nq: [1.0; BLOCK],
                r: [[0.0; BLOCK], [0.0; BLOCK], [0.0; BLOCK], [1.0; BLOCK]],
                nr: [1.0; BLOCK],
                v: [[0.0; BLOCK]; 3],
                g: [0.0; BLOCK],
            };
            for k in 0..rows {
                let t = first + k;
                let (a, s) = row(t);
                let ((q, nq), v, (r, nr)) = match arm_step(arm, a, s, t) {
                    Ok(step) => step,
                    Err(e) => {
                        // The arms go one after the other: an earlier row may still fail for
                        // a later arm, and the first failing row is the one to report.
                        for t in first..t {
                            let (a, s) = row(t);
                            for arm in &spec.arms {
                                arm_step(arm, a, s, t)?;
                            }
                        }
                        return Err(e);
                    }
                };
                for i in 0..4 {
                    (c.q[i][k], c.r[i][k]) = (q[i], r[i]);
                }
                (c.nq[k], c.nr[k]) = (nq, nr);
                for (column, x) in c.v.iter_mut().zip(v) {
                    column[k] = x;
                }
                if let Some(g) = &arm.gripper {
                    c.g[k] = a[g.action];
                }
            }
            let step = match arm.action {
                ResolvedAction::Delta {
                    frame: Frame::Base, ..
                } => Step::Base,
                ResolvedAction::Delta {
                    frame: Frame::Ee, ..
                } => Step::Ee,
                _ => Step::Relative,
            };
            let gripper = arm.gripper.as_ref().map(|g| (g.open, g.closed));
            steps(&c, &mut part[..rows * UNIFIED_DIM], o, step, gripper);
        }
        Ok(())
    })
    .map_err(|(_, e): (usize, CodecError)| e)?;
    out.truncate(n * UNIFIED_DIM);
    Ok((out, mask(spec)))
}

/// How the column pass makes a row's step `(dp, dq)` of its columns, per arm: the old row
/// code's arithmetic, operation for operation.
#[derive(Clone, Copy, Debug)]
enum Step {
    /// `q⁻¹ v` and `q⁻¹ r`: commanded poses, given or from FK.
    Relative,
    /// `q⁻¹ v` and `(q⁻¹ r) q`: a delta in the base frame.
    Base,
    /// `v` and `r` as they are: a delta already in the end-effector frame.
    Ee,
}

/// The column pass of [`to_unified`], with AVX2 where the CPU has it. Only the vector width
/// differs (no fused multiply-adds), so both paths give the same bits.
fn steps(c: &Columns, out: &mut [f64], o: usize, step: Step, gripper: Option<(f64, f64)>) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked on the line above.
        #[allow(unsafe_code)]
        unsafe {
            steps_avx2(c, out, o, step, gripper);
        }
        return;
    }
    steps_portable(c, out, o, step, gripper);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn steps_avx2(c: &Columns, out: &mut [f64], o: usize, step: Step, gripper: Option<(f64, f64)>) {
    steps_portable(c, out, o, step, gripper);
}

#[allow(clippy::inline_always)] // compiled once per instruction set, inside each caller
#[inline(always)]
fn steps_portable(c: &Columns, out: &mut [f64], o: usize, step: Step, gripper: Option<(f64, f64)>) {
    // One loop per kind of step: a `match` on `step` inside the loop kept it from vectorising
    // (65 against 35 µs per 1,000 rows).
    match step {
        Step::Relative => column_pass::<{ Step::Relative as u8 }>(c, out, o, gripper),
        Step::Base => column_pass::<{ Step::Base as u8 }>(c, out, o, gripper),
        Step::Ee => column_pass::<{ Step::Ee as u8 }>(c, out, o, gripper),
    }
}

#[allow(clippy::inline_always)] // as steps_portable
#[inline(always)]
fn column_pass<const STEP: u8>(
    c: &Columns,
    out: &mut [f64],
    o: usize,
    gripper: Option<(f64, f64)>,
) {
    let mut res = [[0.0; BLOCK]; ARM_DIM];
    for k in 0..BLOCK {
        // As `quat_normalize` does it, so that raw quaternions come out with its bits.
        let unit = |x: &[[f64; BLOCK]; 4], n2: f64| {
            let inv = 1.0 / n2.sqrt();
            [x[0][k], x[1][k], x[2][k], x[3][k]].map(|v| v * inv)
        };
        let (q, r) = (unit(&c.q, c.nq[k]), unit(&c.r, c.nr[k]));
        let v = [c.v[0][k], c.v[1][k], c.v[2][k]];
        let inv = quat_conj(q);
        let (dp, dq) = if STEP == Step::Ee as u8 {
            (v, r)
        } else if STEP == Step::Base as u8 {
            (quat_rotate(inv, v), quat_mul(quat_mul(inv, r), q))
        } else {
            (quat_rotate(inv, v), quat_mul(inv, r))
        };
        let dr = quat_to_rotvec_unit(dq);
        for i in 0..3 {
            (res[POS + i][k], res[ROT + i][k]) = (dp[i], dr[i]);
        }
    }
    if let Some((open, closed)) = gripper {
        for (unit, &raw) in res[GRIPPER].iter_mut().zip(&c.g) {
            *unit = gripper_to_unit(raw, open, closed);
        }
    }
    let width = if gripper.is_some() { ARM_DIM } else { GRIPPER };
    for (k, row) in out.chunks_exact_mut(UNIFIED_DIM).enumerate() {
        for (i, v) in row[o..o + width].iter_mut().enumerate() {
            *v = res[i][k];
        }
    }
}

/// A quaternion with its squared norm.
type Normed = (Quat, f64);

/// The step one arm's action commands, as `(q, v, r)` for [`Columns`], each quaternion with its
/// squared norm: the current orientation, and the translation and orientation that [`Step`]
/// turns into the step (for an end-effector-frame delta, the step itself; `q` is then unused).
#[allow(clippy::inline_always)] // a call would pass its vectors through the stack
#[inline(always)]
fn arm_step(arm: &ResolvedArm, a: &[f64], s: &[f64], t: usize) -> Result<(Normed, Vec3, Normed)> {
    const UNIT: Normed = ([0.0, 0.0, 0.0, 1.0], 1.0);
    let (p, q, nq) = state_pose::<true>(arm, s, t)?;
    Ok(match &arm.action {
        ResolvedAction::Absolute { position, rotation } => {
            let target = match rotation {
                Some((sl, repr)) => {
                    quat_in(*repr, at(a, *sl)).map_err(|e| item("actions", t, "rotation", e))?
                }
                None => (q, nq),
            };
            ((q, nq), sub3(vec3(at(a, *position)), p), target)
        }
        ResolvedAction::Joints { indices } => {
            // Validation pairs joint actions with a joint state.
            let ResolvedState::Joints { chain, .. } = &arm.state else {
                return Err(CodecError::Value {
                    arg: "spec",
                    message: "joint actions need a joint state".into(),
                });
            };
            let (target_p, target_q) = fk(chain, at(a, *indices))?;
            ((q, nq), sub3(target_p, p), (target_q, 1.0))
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
            match frame {
                Frame::Ee => (UNIT, dp, (dq, 1.0)),
                // A base-frame step R seen from the end effector is q⁻¹ R q (Step::Base).
                Frame::Base => ((q, nq), dp, (dq, 1.0)),
            }
        }
    })
}

/// A quaternion in `repr` with its squared norm: as read (x, y, z, w) when that norm is safely
/// representable, for the column pass to normalise; converted to a unit one with norm 1
/// otherwise (other representations, and quaternions that need `quat_normalize`'s care).
#[allow(clippy::inline_always)] // as arm_step
#[inline(always)]
fn quat_in(repr: Repr, x: &[f64]) -> std::result::Result<Normed, abot_kinematics::Fault> {
    let q = match repr {
        Repr::QuatXyzw => [x[0], x[1], x[2], x[3]],
        Repr::QuatWxyz => [x[1], x[2], x[3], x[0]],
        _ => return Ok((repr.to_quat(x)?, 1.0)),
    };
    // Inputs are finite (checked up front); in this range the square of the norm and its
    // inverse square root neither overflow nor underflow, as in `quat_normalize`.
    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if (1e-290..=1e290).contains(&n2) {
        return Ok((q, n2));
    }
    Ok((repr.to_quat(x)?, 1.0))
}

/// Unified actions (`t·14`) back to native actions (`t·action_dim`) given the states the
/// robot was in: what a deployed policy sends. Ignored action indices are 0; quaternions come
/// out with w ≥ 0; joint targets come from inverse kinematics seeded at the state's joints
/// (for an arm with more than 6 joints, the solution nearest that seed).
pub fn from_unified(unified: &[f64], states: &[f64], spec: &Resolved) -> Result<Vec<f64>> {
    let (ad, sd) = (spec.spec.action_dim, spec.spec.state_dim);
    let n = paired_rows(("unified", unified, UNIFIED_DIM), states, sd)?;
    let mut out = vec![0.0; n * ad];
    for t in 0..n {
        let s = &states[t * sd..(t + 1) * sd];
        let a = &mut out[t * ad..(t + 1) * ad];
        for arm in &spec.arms {
            let u = &unified[t * UNIFIED_DIM + arm.side.offset()..][..ARM_DIM];
            let (dp, dr) = (vec3(&u[POS..POS + 3]), vec3(&u[ROT..ROT + 3]));
            let (p, q, _) = state_pose::<false>(arm, s, t)?;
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
                a[g.action] = g.open + u[GRIPPER] * (g.closed - g.open);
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

#[cfg(test)]
mod tests {
    use super::*;
    use abot_kinematics::rotation::quat_normalize;

    /// Quaternions the column pass must get right: raw ones at several scales, unit ones
    /// passed with norm 1, the identity, tiny angles (the series branch), half turns (w = 0,
    /// where the canonical sign comes from x, y, z) and negative w.
    fn columns(seed: u64) -> Columns {
        let mut s = seed;
        let mut rand = move || {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let n2 = |q: Quat| q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
        let mut c = Columns {
            q: [[0.0; BLOCK]; 4],
            nq: [0.0; BLOCK],
            r: [[0.0; BLOCK]; 4],
            nr: [0.0; BLOCK],
            v: [[0.0; BLOCK]; 3],
            g: [0.0; BLOCK],
        };
        for k in 0..BLOCK {
            let scale = [1.0, 1e-3, 7.0][k % 3];
            let mut q = [0.0; 4].map(|_| rand() * scale);
            let mut r = match k % 8 {
                0 => [0.0, 0.0, 0.0, 1.0],
                1 => q, // the same orientation as the state: a zero step
                2 => [0.0, -0.6, 0.8, 0.0],
                3 => [0.0, 0.0, -1.0, 0.0],
                _ => [0.0; 4].map(|_| rand()),
            };
            let (mut nq, mut nr) = (n2(q), n2(r));
            if k % 5 == 4 {
                // Converted from another representation: unit already, passed with norm 1.
                (q, nq) = (quat_normalize(q).unwrap(), 1.0);
                (r, nr) = (quat_normalize(r).unwrap(), 1.0);
            }
            for i in 0..4 {
                (c.q[i][k], c.r[i][k]) = (q[i], r[i]);
            }
            (c.nq[k], c.nr[k]) = (nq, nr);
            for column in &mut c.v {
                // Signed zeros too: an end-effector delta must keep them.
                column[k] = if k % 7 == 6 { -0.0 } else { rand() };
            }
            c.g[k] = rand();
        }
        c
    }

    #[test]
    fn column_pass_equals_the_row_formulas_bit_for_bit() {
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        for seed in 0..50 {
            let c = columns(seed);
            for step in [Step::Relative, Step::Base, Step::Ee] {
                let (mut fast, mut portable) = (vec![0.0; 14 * BLOCK], vec![0.0; 14 * BLOCK]);
                steps(&c, &mut fast, 7, step, Some((0.25, -0.5)));
                steps_portable(&c, &mut portable, 7, step, Some((0.25, -0.5)));
                for (k, (row, other)) in fast.chunks(14).zip(portable.chunks(14)).enumerate() {
                    // What the row code did: `quat_normalize` on raw quaternions, unit ones
                    // used as they are.
                    let unit = |x: &[[f64; BLOCK]; 4], n: f64| {
                        let q = [x[0][k], x[1][k], x[2][k], x[3][k]];
                        if n.to_bits() == 1.0f64.to_bits() {
                            q
                        } else {
                            quat_normalize(q).unwrap()
                        }
                    };
                    let q = unit(&c.q, c.nq[k]);
                    let inv = quat_conj(q);
                    let v = [c.v[0][k], c.v[1][k], c.v[2][k]];
                    let r = unit(&c.r, c.nr[k]);
                    // The old `arm_delta`: end-effector deltas went straight through.
                    let (dp, dq) = match step {
                        Step::Relative => (quat_rotate(inv, v), quat_mul(inv, r)),
                        Step::Base => (quat_rotate(inv, v), quat_mul(quat_mul(inv, r), q)),
                        Step::Ee => (v, r),
                    };
                    let mut want = [0.0; 14];
                    want[7..10].copy_from_slice(&dp);
                    want[10..13].copy_from_slice(&quat_to_rotvec_unit(dq));
                    want[13] = gripper_to_unit(c.g[k], 0.25, -0.5);
                    assert_eq!(bits(row), bits(&want), "seed {seed}, row {k}, {step:?}");
                    assert_eq!(bits(other), bits(&want), "seed {seed}, row {k}, {step:?}");
                }
            }
        }
    }
}
