//! Serial kinematic chains from a URDF and their batched forward kinematics.

use crate::error::{Fault, KinError, Result};
use crate::parallel::map_items;
use crate::rotation::{
    add3, cross, norm3, orthogonal_quat, quat_canonical, quat_to_rotvec_unit, scale3, sub3, Mat3,
    Vec3,
};
use crate::urdf::{mat_mul, mat_vec, JointKind, Pose, Urdf};
use std::collections::HashMap;

#[derive(Debug, Clone, PartialEq)]
enum Motion {
    /// `R(q) = R_o + sin q · A + (1 − cos q) · B` with `A = R_o [u]×`, `B = R_o [u]×²`.
    Revolute { a: Mat3, b: Mat3 },
    /// `p(q) = p_o + q · R_o u`.
    Prismatic { dir: Vec3 },
}

/// One movable joint with the fixed transform that precedes it folded in.
#[derive(Debug, Clone, PartialEq)]
struct Segment {
    pre: Pose,
    /// The joint axis in the frame before the joint (`pre.r · axis`).
    axis: Vec3,
    motion: Motion,
}

/// The joints from a base link to a tip link, ready for forward kinematics.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    segments: Vec<Segment>,
    /// Fixed transform from the last movable joint to the tip (and the tcp offset, if any).
    tip: Pose,
    /// Names of the movable joints, base to tip.
    pub joint_names: Vec<String>,
    /// `(lower, upper)` per movable joint; continuous joints are `(−∞, ∞)`.
    pub limits: Vec<(f64, f64)>,
    /// The base link's name.
    pub base_link: String,
    /// The tip link's name.
    pub tip_link: String,
}

fn transpose(m: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| m[j][i]))
}

fn skew(u: Vec3) -> Mat3 {
    [[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]]
}

impl Chain {
    /// Builds the chain from `base_link` to `tip_link`, optionally followed by a fixed `tcp`
    /// offset given as URDF-style `(xyz, rpy)`.
    pub fn new(
        urdf: &Urdf,
        base_link: &str,
        tip_link: &str,
        tcp: Option<(Vec3, Vec3)>,
    ) -> Result<Self> {
        let err = |element: String, message: String| KinError::Urdf {
            source_name: urdf.source_name.clone(),
            element,
            message,
        };
        for (role, link) in [("base_link", base_link), ("tip_link", tip_link)] {
            if !urdf.links.iter().any(|l| l == link) {
                let known = urdf
                    .links
                    .iter()
                    .map(|l| format!("{l:?}"))
                    .collect::<Vec<_>>()
                    .join(", ");
                return Err(err(
                    format!("{role} {link:?}"),
                    format!("no such link; the links are {known}"),
                ));
            }
        }
        let path = joint_path(urdf, base_link, tip_link)?;

        let mut segments = Vec::new();
        let (mut joint_names, mut limits) = (Vec::new(), Vec::new());
        let mut acc = Pose::IDENTITY;
        for &ji in &path {
            let j = &urdf.joints[ji];
            let here = format!("joint {:?} (line {})", j.name, j.line);
            acc = acc.then(&j.origin);
            let motion = match j.kind {
                JointKind::Fixed => continue,
                JointKind::Floating | JointKind::Planar => {
                    return Err(err(
                        here,
                        format!("{:?} joints cannot be part of a serial chain", j.kind)
                            .to_lowercase(),
                    ));
                }
                _ if j.mimic => {
                    return Err(err(
                        here,
                        "mimic joints on the chain are not supported".into(),
                    ));
                }
                JointKind::Revolute | JointKind::Continuous => {
                    let k = skew(j.axis);
                    let a = mat_mul(&acc.r, &k);
                    Motion::Revolute {
                        a,
                        b: mat_mul(&a, &k),
                    }
                }
                JointKind::Prismatic => Motion::Prismatic {
                    dir: mat_vec(&acc.r, j.axis),
                },
            };
            segments.push(Segment {
                pre: acc,
                axis: mat_vec(&acc.r, j.axis),
                motion,
            });
            joint_names.push(j.name.clone());
            limits.push(j.limit.unwrap_or((f64::NEG_INFINITY, f64::INFINITY)));
            acc = Pose::IDENTITY;
        }
        if segments.is_empty() {
            return Err(err(
                format!("tip_link {tip_link:?}"),
                format!("the chain from base_link {base_link:?} has no movable joint"),
            ));
        }
        if let Some((xyz, rpy)) = tcp {
            if !xyz.iter().chain(&rpy).all(|v| v.is_finite()) {
                return Err(KinError::shape("tcp", "xyz and rpy must be finite"));
            }
            acc = acc.then(&Pose::from_xyz_rpy(xyz, rpy));
        }
        Ok(Self {
            segments,
            tip: acc,
            joint_names,
            limits,
            base_link: base_link.into(),
            tip_link: tip_link.into(),
        })
    }

    /// Number of movable joints.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.segments.len()
    }

    /// Pose of the tip in the base frame for one joint vector (`q.len() == dof`, finite).
    #[must_use]
    pub fn fk_one(&self, q: &[f64]) -> Pose {
        self.fk_with(q, |_, _, _| {})
    }

    /// Forward kinematics that also reports each joint's axis and origin in the base frame.
    fn fk_with(&self, q: &[f64], mut joint: impl FnMut(usize, Vec3, Vec3)) -> Pose {
        let mut r: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let mut p: Vec3 = [0.0; 3];
        for (i, (seg, &qi)) in self.segments.iter().zip(q).enumerate() {
            joint(i, mat_vec(&r, seg.axis), add3(p, mat_vec(&r, seg.pre.p)));
            let (m, off) = match &seg.motion {
                Motion::Revolute { a, b } => {
                    let (s, c) = qi.sin_cos();
                    let v = 1.0 - c;
                    let m: Mat3 = std::array::from_fn(|i| {
                        std::array::from_fn(|k| seg.pre.r[i][k] + s * a[i][k] + v * b[i][k])
                    });
                    (m, seg.pre.p)
                }
                Motion::Prismatic { dir } => (seg.pre.r, add3(seg.pre.p, scale3(*dir, qi))),
            };
            p = add3(p, mat_vec(&r, off));
            r = mat_mul(&r, &m);
        }
        p = add3(p, mat_vec(&r, self.tip.p));
        r = mat_mul(&r, &self.tip.r);
        Pose { r, p }
    }

    /// Joint values that put the tip at `target` (base frame), starting from `seed`.
    ///
    /// Gauss–Newton steps with the Jacobian's pseudo-inverse: each step is the smallest joint
    /// change, so from a nearby seed it converges to the nearby solution (for a redundant arm,
    /// one of many). Returns `None` when it does not reach 1e-10 (m + rad).
    #[must_use]
    pub fn ik(&self, target: &Pose, seed: &[f64]) -> Option<Vec<f64>> {
        let n = self.dof();
        let mut q = seed.to_vec();
        let mut axes = vec![([0.0; 3], [0.0; 3]); n];
        let mut best = f64::INFINITY;
        for _ in 0..200 {
            let tip = self.fk_with(&q, |i, a, o| axes[i] = (a, o));
            let ep = sub3(target.p, tip.p);
            let rel = mat_mul(&target.r, &transpose(&tip.r));
            let er = quat_to_rotvec_unit(orthogonal_quat(&rel));
            let err = norm3(ep) + norm3(er);
            if err < 1e-13 || (err < 1e-10 && err >= best * 0.5) {
                return Some(q);
            }
            best = best.min(err);
            let j = nalgebra::DMatrix::from_fn(6, n, |row, col| {
                let (a, o) = axes[col];
                let lin = match self.segments[col].motion {
                    Motion::Revolute { .. } => cross(a, sub3(tip.p, o)),
                    Motion::Prismatic { .. } => a,
                };
                let ang = match self.segments[col].motion {
                    Motion::Revolute { .. } => a,
                    Motion::Prismatic { .. } => [0.0; 3],
                };
                if row < 3 {
                    lin[row]
                } else {
                    ang[row - 3]
                }
            });
            let e = nalgebra::DVector::from_row_slice(&[ep[0], ep[1], ep[2], er[0], er[1], er[2]]);
            let dq = j.svd(true, true).solve(&e, 1e-12).ok()?;
            // Near a singularity the pseudo-inverse step can be huge and jump to another
            // solution branch: cap it so the search stays by the seed.
            let step = dq.amax();
            let shrink = if step > 0.1 { 0.1 / step } else { 1.0 };
            for (qi, d) in q.iter_mut().zip(dq.iter()) {
                *qi += shrink * d;
            }
        }
        None
    }

    fn map_q(
        &self,
        q: &[f64],
        n: usize,
        width: usize,
        f: impl Fn(&Pose, &mut [f64]) + Sync,
    ) -> Result<Vec<f64>> {
        let d = self.dof();
        if q.len() != n * d {
            return Err(KinError::shape(
                "q",
                format!("expected {n} x {d} joint values, got {}", q.len()),
            ));
        }
        map_items(n, width, |i, o| {
            let qi = &q[i * d..(i + 1) * d];
            if let Some(component) = qi.iter().position(|v| !v.is_finite()) {
                return Err(Fault::NonFinite {
                    component,
                    value: qi[component],
                });
            }
            f(&self.fk_one(qi), o);
            Ok(())
        })
        .map_err(crate::rotation::item_err("q"))
    }

    /// Homogeneous transforms (`n·16` values, row-major 4×4) for `n` joint vectors.
    pub fn fk(&self, q: &[f64], n: usize) -> Result<Vec<f64>> {
        self.map_q(q, n, 16, |t, o| {
            for i in 0..3 {
                o[4 * i..4 * i + 3].copy_from_slice(&t.r[i]);
                o[4 * i + 3] = t.p[i];
            }
            o[15] = 1.0;
        })
    }

    /// Positions (`n·3`) and canonical quaternions `[x, y, z, w]` (`n·4`) for `n` joint vectors.
    pub fn fk_pos_quat(&self, q: &[f64], n: usize) -> Result<(Vec<f64>, Vec<f64>)> {
        let both = self.map_q(q, n, 7, |t, o| {
            o[..3].copy_from_slice(&t.p);
            o[3..].copy_from_slice(&quat_canonical(orthogonal_quat(&t.r)));
        })?;
        let (mut pos, mut quat) = (
            Vec::with_capacity(both.len() * 3 / 7),
            Vec::with_capacity(both.len() * 4 / 7),
        );
        for item in both.chunks_exact(7) {
            pos.extend_from_slice(&item[..3]);
            quat.extend_from_slice(&item[3..]);
        }
        Ok((pos, quat))
    }
}

/// Indices of the joints from `base_link` down to `tip_link`.
fn joint_path(urdf: &Urdf, base_link: &str, tip_link: &str) -> Result<Vec<usize>> {
    let err = |element: String, message: String| KinError::Urdf {
        source_name: urdf.source_name.clone(),
        element,
        message,
    };
    let parent_of: HashMap<&str, usize> = urdf
        .joints
        .iter()
        .enumerate()
        .map(|(i, j)| (j.child.as_str(), i))
        .collect();
    let mut path = Vec::new();
    let mut link = tip_link;
    while link != base_link {
        let Some(&j) = parent_of.get(link) else {
            return Err(err(
                format!("tip_link {tip_link:?}"),
                format!("not connected to base_link {base_link:?}: walking up from the tip ends at the root link {link:?}"),
            ));
        };
        if path.len() > urdf.joints.len() {
            return Err(err(
                format!("link {link:?}"),
                "the joints form a cycle".into(),
            ));
        }
        path.push(j);
        link = &urdf.joints[j].parent;
    }
    path.reverse();
    Ok(path)
}
