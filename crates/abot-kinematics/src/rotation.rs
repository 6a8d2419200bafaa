//! Rotation representations and the conversions between them.
//!
//! Conventions: quaternions are `[x, y, z, w]` (scalar last); rotation vectors are `θ·k` with
//! θ ∈ [0, π] (the w ≥ 0 hemisphere); matrices are row-major `m[row][col]` and act on column
//! vectors; Euler sequences follow scipy (lower case extrinsic, upper case intrinsic).

use crate::error::{Fault, KinError, Result};
use crate::parallel::map_items;
use std::f64::consts::TAU;

/// A quaternion `[x, y, z, w]`.
pub type Quat = [f64; 4];
/// A 3-vector.
pub type Vec3 = [f64; 3];
/// A row-major 3×3 matrix.
pub type Mat3 = [[f64; 3]; 3];

/// glibc's `atan2` falls into slow paths for many ordinary inputs (≈ 35 ns a call here, most of
/// a conversion's time); the FreeBSD-derived `libm` crate's is < 1 ulp and ≈ 11 ns.
#[inline]
fn atan2(y: f64, x: f64) -> f64 {
    libm::atan2(y, x)
}

/// `atan2(y, x)` for `y, x ≥ 0`, as the rotation-vector angle needs (`|v|` against `w ≥ 0`).
///
/// Branch-free, so the random signs and sizes of real rotations cost no mispredictions, and
/// within ≈ 1 ulp of the correctly rounded value (`first_quadrant_atan2_is_within_2_ulp`).
/// With `t = min / max ∈ [0, 1]`, t above tan(π/8) is reduced by
/// atan(t) = π/4 + atan((t − 1)/(t + 1)); then atan(u) = u + u·z·P(z), z = u², where P of degree
/// 10 interpolates (atan(√z)/√z − 1)/z at the 11 Chebyshev nodes of [0, tan²(π/8)]
/// (`scripts/fit_atan.py` recomputes the coefficients). A NaN in either argument gives NaN.
#[inline]
#[must_use]
pub fn atan2_first_quadrant(y: f64, x: f64) -> f64 {
    const P: [f64; 11] = [
        -0.333_333_333_333_333_3,
        0.199_999_999_999_955_2,
        -0.142_857_142_846_665_42,
        0.111_111_110_152_563_61,
        -0.090_909_045_781_239_03,
        0.076_921_831_908_260_87,
        -0.066_645_114_473_819_48,
        0.058_581_489_128_022_1,
        -0.050_854_497_379_402_6,
        0.039_231_658_295_587_19,
        -0.019_176_887_119_062_26,
    ];
    const TAN_PI_8: f64 = 0.414_213_562_373_095_1;
    // π/4 and π/2 as a double plus the rounding error of that double.
    const PI_4: (f64, f64) = (std::f64::consts::FRAC_PI_4, 3.061_616_997_868_383e-17);
    const PI_2: (f64, f64) = (std::f64::consts::FRAC_PI_2, 6.123_233_995_736_766e-17);
    let swap = y > x;
    let (lo, hi) = if swap { (x, y) } else { (y, x) };
    // One division: atan(lo/hi) directly, or π/4 + atan((lo − hi)/(lo + hi)) above tan(π/8).
    let big = lo > TAN_PI_8 * hi;
    let (num, den) = if big { (lo - hi, lo + hi) } else { (lo, hi) };
    // atan2(0, 0) = 0, as libm gives, instead of 0/0.
    let u = if den == 0.0 { 0.0 } else { num / den };
    let z = u * u;
    // Estrin's scheme: the terms' products are independent, so the polynomial costs about four
    // multiplication latencies instead of ten.
    let (z2, z4) = (z * z, z * z * (z * z));
    let c = |i: usize| P[i] + z * P[i + 1];
    let p = (c(0) + z2 * c(2)) + z4 * ((c(4) + z2 * c(6)) + z4 * (c(8) + z2 * P[10]));
    let a = u + u * z * p;
    let (off, off_lo) = if big { PI_4 } else { (0.0, 0.0) };
    let r = off + (a + off_lo);
    if swap {
        PI_2.0 - (r - PI_2.1)
    } else {
        r
    }
}

/// Below this angle the series expansions replace `θ / sin(θ/2)` (as scipy does).
const SMALL_ANGLE: f64 = 1e-3;

// ---------------------------------------------------------------------------------------------
// Small vector and quaternion algebra.

/// Dot product.
#[inline]
#[must_use]
pub fn dot3(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Cross product `a × b`.
#[inline]
#[must_use]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `a · s`.
#[inline]
#[must_use]
pub fn scale3(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a + b`.
#[inline]
#[must_use]
pub fn add3(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a − b`.
#[inline]
#[must_use]
pub fn sub3(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Euclidean norm that neither underflows nor overflows for any finite input.
#[inline]
pub(crate) fn norm3(v: Vec3) -> f64 {
    let n2 = dot3(v, v);
    if (1e-290..=1e290).contains(&n2) {
        return n2.sqrt();
    }
    let m = v[0].abs().max(v[1].abs()).max(v[2].abs());
    if m == 0.0 {
        return 0.0;
    }
    // Divide rather than multiply by 1/m: 1/m overflows for subnormal m.
    let s = v.map(|x| x / m);
    m * dot3(s, s).sqrt()
}

/// Hamilton product `a ⊗ b` (apply `b` first, then `a`).
#[inline]
#[must_use]
pub fn quat_mul(a: Quat, b: Quat) -> Quat {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// The conjugate, which is the inverse of a unit quaternion.
#[inline]
#[must_use]
pub fn quat_conj(q: Quat) -> Quat {
    [-q[0], -q[1], -q[2], q[3]]
}

/// Rotates `v` by the unit quaternion `q`.
#[inline]
#[must_use]
pub fn quat_rotate(q: Quat, v: Vec3) -> Vec3 {
    let u = [q[0], q[1], q[2]];
    let t = scale3(cross(u, v), 2.0);
    add3(add3(v, scale3(t, q[3])), cross(u, t))
}

fn check_finite(x: &[f64]) -> Result<(), Fault> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(component) => Err(Fault::NonFinite {
            component,
            value: x[component],
        }),
        None => Ok(()),
    }
}

/// Normalises a finite quaternion without underflow or overflow; zero norm is an error.
#[inline]
pub fn quat_normalize(q: Quat) -> Result<Quat, Fault> {
    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    // A NaN or inf component makes n2 NaN or inf, so the common case needs no other check.
    if (1e-290..=1e290).contains(&n2) {
        let inv = 1.0 / n2.sqrt();
        return Ok(q.map(|v| v * inv));
    }
    quat_normalize_slow(q)
}

#[cold]
fn quat_normalize_slow(q: Quat) -> Result<Quat, Fault> {
    check_finite(&q)?;
    let m = q.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if m == 0.0 {
        return Err(Fault::ZeroNorm);
    }
    let s = q.map(|v| v / m);
    let n = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + s[3] * s[3]).sqrt();
    Ok(s.map(|v| v / n))
}

/// The representative of `±q` with w > 0 (ties broken by x, then y, then z, as scipy does).
#[inline]
#[must_use]
pub fn quat_canonical(q: Quat) -> Quat {
    let flip = if q[3] > 0.0 {
        false
    } else if q[3] < 0.0 {
        true
    } else if q[0] != 0.0 {
        q[0] < 0.0
    } else if q[1] != 0.0 {
        q[1] < 0.0
    } else {
        q[2] < 0.0
    };
    if flip {
        q.map(|v| -v)
    } else {
        q
    }
}

/// Rotation vector of a unit quaternion, in the θ ∈ [0, π] convention.
///
/// Always inlined: called, its quaternion and result cross the stack as scalar stores read
/// back as vector loads, a store-forwarding stall that cost twice the arithmetic.
#[allow(clippy::inline_always)] // measured: see the doc comment
#[inline(always)]
#[must_use]
pub fn quat_to_rotvec_unit(q: Quat) -> Vec3 {
    let q = quat_canonical(q);
    let v = [q[0], q[1], q[2]];
    // |v| <= 1, so only underflow can happen, and only when θ is tiny: the series below then
    // gives 2v, which is exact to first order whatever `s` came out as.
    let s = dot3(v, v).sqrt();
    let angle = 2.0 * atan2_first_quadrant(s, q[3]);
    // For a unit quaternion |v| = sin(θ/2); dividing by it directly avoids a sin() call. Both
    // sides are computed and one selected: without a branch, a loop over rows vectorises.
    let a2 = angle * angle;
    let series = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0;
    let scale = if angle <= SMALL_ANGLE {
        series
    } else {
        angle / s
    };
    scale3(v, scale)
}

/// Unit quaternion of a rotation vector (any angle; w < 0 when θ > π, as scipy returns).
#[inline]
#[must_use]
pub fn rotvec_to_quat(r: Vec3) -> Quat {
    let angle = norm3(r);
    let scale = if angle <= SMALL_ANGLE {
        let a2 = angle * angle;
        0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    } else {
        (0.5 * angle).sin() / angle
    };
    [
        r[0] * scale,
        r[1] * scale,
        r[2] * scale,
        (0.5 * angle).cos(),
    ]
}

/// Rotation matrix of a unit quaternion.
#[must_use]
pub fn quat_to_matrix(q: Quat) -> Mat3 {
    let [x, y, z, w] = q;
    let (xx, yy, zz) = (x * x, y * y, z * z);
    let (xy, xz, yz) = (x * y, x * z, y * z);
    let (wx, wy, wz) = (w * x, w * y, w * z);
    [
        [1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)],
        [2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)],
        [2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)],
    ]
}

fn det3(m: &Mat3) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// Whether `m mᵀ` is the identity within scipy 1.17's `isclose(atol=1e-12, rtol=1e-5)` test;
/// matrices that fail it are projected onto the nearest rotation, as scipy does.
fn is_orthogonal(m: &Mat3) -> bool {
    for i in 0..3 {
        for j in 0..3 {
            let g = m[i][0] * m[j][0] + m[i][1] * m[j][1] + m[i][2] * m[j][2];
            let eye = if i == j { 1.0 } else { 0.0 };
            if (g - eye).abs() > 1e-12 + 1e-5 * eye {
                return false;
            }
        }
    }
    true
}

/// The rotation nearest to `m` in the Frobenius norm: `U Vᵀ` from its SVD (polar factor).
fn nearest_rotation(m: &Mat3) -> Result<Mat3, Fault> {
    let a = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let svd = nalgebra::linalg::SVD::try_new(a, true, true, f64::EPSILON, 10_000)
        .ok_or(Fault::NoConvergence)?;
    // Both factors exist because they were asked for above.
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(Fault::NoConvergence);
    };
    let r = u * v_t;
    if r.iter().any(|v| !v.is_finite()) {
        return Err(Fault::NoConvergence);
    }
    Ok(std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])))
}

/// Unit quaternion (not canonicalised) of an exact rotation matrix (Shepperd's method: pivot on
/// the largest of the diagonal and the trace).
pub(crate) fn orthogonal_quat(m: &Mat3) -> Quat {
    let trace = m[0][0] + m[1][1] + m[2][2];
    let decision = [m[0][0], m[1][1], m[2][2], trace];
    let mut choice = 0;
    for (k, &d) in decision.iter().enumerate().skip(1) {
        if d > decision[choice] {
            choice = k;
        }
    }
    let mut q = [0.0; 4];
    if choice == 3 {
        q[0] = m[2][1] - m[1][2];
        q[1] = m[0][2] - m[2][0];
        q[2] = m[1][0] - m[0][1];
        q[3] = 1.0 + trace;
    } else {
        let i = choice;
        let j = (i + 1) % 3;
        let k = (j + 1) % 3;
        q[i] = 1.0 - trace + 2.0 * m[i][i];
        q[j] = m[j][i] + m[i][j];
        q[k] = m[k][i] + m[i][k];
        q[3] = m[k][j] - m[j][k];
    }
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    q.map(|v| v / n)
}

/// Unit quaternion of a rotation matrix; a matrix that is not orthonormal is first projected to
/// the nearest rotation. A determinant ≤ 0 is an error.
pub fn matrix_to_quat(m: &Mat3) -> Result<Quat, Fault> {
    check_finite(m.as_flattened())?;
    // A positive scale does not change the rotation; far from 1 it would overflow the
    // determinant and the SVD, so bring such matrices back to unit size first.
    let big = m.as_flattened().iter().fold(0.0_f64, |a, v| a.max(v.abs()));
    let scaled;
    let m = if big > 1e100 || (big < 1e-100 && big > 0.0) {
        scaled = m.map(|row| row.map(|v| v / big));
        &scaled
    } else {
        m
    };
    let det = det3(m);
    if det.is_nan() || det <= 0.0 {
        return Err(Fault::NonPositiveDet { det });
    }
    if is_orthogonal(m) {
        Ok(orthogonal_quat(m))
    } else {
        Ok(orthogonal_quat(&nearest_rotation(m)?))
    }
}

// ---------------------------------------------------------------------------------------------
// Euler angles.

/// An Euler sequence as scipy names it: three axes, extrinsic (`"xyz"`) or intrinsic (`"XYZ"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EulerSeq {
    /// Axis indices (0 = x, 1 = y, 2 = z) in the order the string names them.
    pub axes: [usize; 3],
    /// Lower case: rotations about the fixed frame's axes.
    pub extrinsic: bool,
}

impl EulerSeq {
    /// Parses `"xyz"`, `"ZYX"`, `"zxz"`, … (all 12 sequences, either case).
    pub fn parse(seq: &str) -> Result<Self> {
        let bad = || KinError::UnknownOption {
            arg: "seq",
            value: seq.to_owned(),
            expected: "three axes from 'xyz' (extrinsic) or 'XYZ' (intrinsic), no axis twice in \
                       a row, e.g. 'xyz', 'ZYX', 'zxz'",
        };
        let b = seq.as_bytes();
        if b.len() != 3 {
            return Err(bad());
        }
        let extrinsic = b.iter().all(|c| matches!(c, b'x' | b'y' | b'z'));
        let intrinsic = b.iter().all(|c| matches!(c, b'X' | b'Y' | b'Z'));
        if !(extrinsic || intrinsic) {
            return Err(bad());
        }
        let axes = [0, 1, 2].map(|i| usize::from(b[i].to_ascii_lowercase() - b'x'));
        if axes[0] == axes[1] || axes[1] == axes[2] {
            return Err(bad());
        }
        Ok(Self { axes, extrinsic })
    }
}

fn axis_quat(axis: usize, angle: f64) -> Quat {
    let (s, c) = (0.5 * angle).sin_cos();
    let mut q = [0.0, 0.0, 0.0, c];
    q[axis] = s;
    q
}

/// Unit quaternion of Euler angles (radians) in the given sequence.
#[must_use]
pub fn euler_to_quat(e: Vec3, seq: EulerSeq) -> Quat {
    let [a, b, c] = [0, 1, 2].map(|i| axis_quat(seq.axes[i], e[i]));
    if seq.extrinsic {
        quat_mul(c, quat_mul(b, a))
    } else {
        quat_mul(a, quat_mul(b, c))
    }
}

/// Euler angles of a unit quaternion: first and third in [−π, π], the second in [0, π] for
/// symmetric sequences (`"zxz"`) and [−π/2, π/2] otherwise.
///
/// The quaternion method of Bernardes & Viollet (2022). Its closed form stays a valid
/// decomposition right up to gimbal lock, so unlike scipy (which switches to a degenerate
/// formula within 1e-7 rad of it, costing up to that much accuracy) we apply scipy's convention —
/// third angle 0 — only where the decomposition is exactly degenerate.
#[must_use]
pub fn quat_to_euler(q: Quat, seq: EulerSeq) -> Vec3 {
    use std::f64::consts::{FRAC_PI_2, PI};
    // The method is written for extrinsic sequences; an intrinsic one is the reversed extrinsic.
    let [i, j, mut k] = if seq.extrinsic {
        seq.axes
    } else {
        [seq.axes[2], seq.axes[1], seq.axes[0]]
    };
    let symmetric = i == k;
    if symmetric {
        k = 3 - i - j;
    }
    // Parity of the permutation (i, j, k): +1 even, −1 odd.
    let sign = ((i as i64 - j as i64) * (j as i64 - k as i64) * (k as i64 - i as i64) / 2) as f64;
    let (a, b, c, d) = if symmetric {
        (q[3], q[i], q[j], q[k] * sign)
    } else {
        (
            q[3] - q[j],
            q[i] + q[k] * sign,
            q[j] + q[3],
            q[k] * sign - q[i],
        )
    };
    let (first, third) = if seq.extrinsic { (0, 2) } else { (2, 0) };
    let ab = a.hypot(b);
    let cd = c.hypot(d);
    let mut angles = [0.0; 3];
    angles[1] = 2.0 * atan2(cd, ab);
    let half_sum = atan2(b, a);
    let half_diff = atan2(d, c);
    // Exactly degenerate: the first and third axes coincide; put it all in the first angle.
    if cd == 0.0 {
        angles[0] = 2.0 * half_sum;
    } else if ab == 0.0 {
        angles[0] = if seq.extrinsic {
            -2.0 * half_diff
        } else {
            2.0 * half_diff
        };
    } else {
        angles[first] = half_sum - half_diff;
        angles[third] = half_sum + half_diff;
    }
    if !symmetric {
        angles[third] *= sign;
        angles[1] -= FRAC_PI_2;
    }
    angles.map(|x| {
        if x < -PI {
            x + 2.0 * PI
        } else if x > PI {
            x - 2.0 * PI
        } else {
            x
        }
    })
}

// ---------------------------------------------------------------------------------------------
// The 6-D representation: the first two columns of R, `[R[:,0], R[:,1]]`.

/// Rotation matrix from a 6-D vector `[a1, a2]` by Gram–Schmidt: `b1 = a1/|a1|`, `b2` the unit
/// part of `a2` orthogonal to `b1`, `b3 = b1 × b2`.
pub fn rot6d_to_matrix(x: &[f64]) -> Result<Mat3, Fault> {
    check_finite(x)?;
    let a1 = [x[0], x[1], x[2]];
    let a2 = [x[3], x[4], x[5]];
    let n1 = norm3(a1);
    if n1 == 0.0 {
        return Err(Fault::Degenerate6d {
            why: "the first column is zero",
        });
    }
    let b1 = a1.map(|x| x / n1);
    let u = sub3(a2, scale3(b1, dot3(b1, a2)));
    let n2 = norm3(u);
    // Below this the direction of u is rounding noise, not information.
    if n2 <= 1e-12 * norm3(a2) || n2 == 0.0 {
        return Err(Fault::Degenerate6d {
            why: "the second column is zero or parallel to the first",
        });
    }
    let b2 = u.map(|x| x / n2);
    let b3 = cross(b1, b2);
    Ok([
        [b1[0], b2[0], b3[0]],
        [b1[1], b2[1], b3[1]],
        [b1[2], b2[2], b3[2]],
    ])
}

// ---------------------------------------------------------------------------------------------
// Representations and batch conversion.

/// A rotation representation, as named in the Python API.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Repr {
    /// `"rotvec"`: axis × angle (3).
    Rotvec,
    /// `"quat_xyzw"`: scalar-last quaternion (4).
    QuatXyzw,
    /// `"quat_wxyz"`: scalar-first quaternion (4).
    QuatWxyz,
    /// `"matrix"`: row-major 3×3 (9).
    Matrix,
    /// `"rot6d"`: the first two columns of the matrix (6).
    Rot6d,
    /// `"euler_<seq>"`: three angles in radians.
    Euler(EulerSeq),
}

impl Repr {
    /// Parses `"rotvec"`, `"quat_xyzw"`, `"quat_wxyz"`, `"matrix"`, `"rot6d"` or `"euler_<seq>"`.
    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name {
            "rotvec" => Self::Rotvec,
            "quat_xyzw" => Self::QuatXyzw,
            "quat_wxyz" => Self::QuatWxyz,
            "matrix" => Self::Matrix,
            "rot6d" => Self::Rot6d,
            _ => match name.strip_prefix("euler_") {
                Some(seq) => {
                    Self::Euler(EulerSeq::parse(seq).map_err(|_| KinError::UnknownOption {
                        arg: "repr",
                        value: name.to_owned(),
                        expected: REPR_NAMES,
                    })?)
                }
                None => {
                    return Err(KinError::UnknownOption {
                        arg: "repr",
                        value: name.to_owned(),
                        expected: REPR_NAMES,
                    })
                }
            },
        })
    }

    /// Values per rotation.
    #[must_use]
    pub fn width(self) -> usize {
        match self {
            Self::Rotvec | Self::Euler(_) => 3,
            Self::QuatXyzw | Self::QuatWxyz => 4,
            Self::Rot6d => 6,
            Self::Matrix => 9,
        }
    }

    /// Unit quaternion of one rotation given in this representation.
    ///
    /// The scalar-last quaternion, the commonest source layout, is always inlined: returned
    /// from a call, the quaternion went through the stack as scalar stores read back as vector
    /// loads, a store-forwarding stall that cost more than the normalisation itself.
    #[allow(clippy::inline_always)] // measured: see the doc comment
    #[inline(always)]
    pub fn to_quat(self, x: &[f64]) -> Result<Quat, Fault> {
        match self {
            Self::QuatXyzw => quat_normalize([x[0], x[1], x[2], x[3]]),
            _ => self.to_quat_other(x),
        }
    }

    fn to_quat_other(self, x: &[f64]) -> Result<Quat, Fault> {
        match self {
            Self::Rotvec => {
                check_finite(x)?;
                let r = [x[0], x[1], x[2]];
                if r.iter().any(|v| v.abs() > 1e150) && !norm3(r).is_finite() {
                    return Err(Fault::Overflow);
                }
                Ok(rotvec_to_quat(r))
            }
            Self::QuatXyzw => quat_normalize([x[0], x[1], x[2], x[3]]),
            Self::QuatWxyz => {
                // Check in the caller's layout so that the first bad component is named.
                check_finite(&x[..4])?;
                quat_normalize([x[1], x[2], x[3], x[0]])
            }
            Self::Matrix => {
                let m = [[x[0], x[1], x[2]], [x[3], x[4], x[5]], [x[6], x[7], x[8]]];
                matrix_to_quat(&m)
            }
            Self::Rot6d => Ok(orthogonal_quat(&rot6d_to_matrix(x)?)),
            Self::Euler(seq) => {
                check_finite(x)?;
                Ok(euler_to_quat([x[0], x[1], x[2]], seq))
            }
        }
    }

    /// Writes the unit quaternion `q` in this representation into `out` (`width()` values).
    #[inline]
    pub fn write_quat(self, q: Quat, out: &mut [f64]) {
        match self {
            Self::Rotvec => out.copy_from_slice(&quat_to_rotvec_unit(q)),
            Self::QuatXyzw => out.copy_from_slice(&q),
            Self::QuatWxyz => out.copy_from_slice(&[q[3], q[0], q[1], q[2]]),
            Self::Matrix => out.copy_from_slice(quat_to_matrix(q).as_flattened()),
            Self::Rot6d => {
                let m = quat_to_matrix(q);
                out.copy_from_slice(&[m[0][0], m[1][0], m[2][0], m[0][1], m[1][1], m[2][1]]);
            }
            Self::Euler(seq) => out.copy_from_slice(&quat_to_euler(q, seq)),
        }
    }
}

const REPR_NAMES: &str = "'rotvec', 'quat_xyzw', 'quat_wxyz', 'matrix', 'rot6d' or 'euler_<seq>' \
                          with seq one of scipy's 12 sequences in either case (e.g. 'euler_xyz', \
                          'euler_ZYX')";

pub(crate) fn items(arg: &'static str, x: &[f64], width: usize) -> Result<usize> {
    if !x.len().is_multiple_of(width) {
        return Err(KinError::shape(
            arg,
            format!("{} values do not split into rotations of {width}", x.len()),
        ));
    }
    Ok(x.len() / width)
}

pub(crate) fn item_err(arg: &'static str) -> impl Fn((usize, Fault)) -> KinError {
    move |(index, fault)| KinError::Item { arg, index, fault }
}

/// Converts every rotation of `x` (flat, `repr.width()` values each) to unit quaternions.
pub fn to_quats(arg: &'static str, x: &[f64], repr: Repr) -> Result<Vec<f64>> {
    let w = repr.width();
    let n = items(arg, x, w)?;
    map_items(n, 4, |i, o| {
        o.copy_from_slice(&repr.to_quat(&x[i * w..(i + 1) * w])?);
        Ok(())
    })
    .map_err(item_err(arg))
}

/// Converts every rotation of `x` from `src` to `dst` in one pass.
///
/// `arg` names `x` in error messages. Rotation vectors come out canonical (θ ∈ [0, π]); matrices
/// that are not orthonormal are projected onto the nearest rotation.
pub fn convert(arg: &'static str, x: &[f64], src: Repr, dst: Repr) -> Result<Vec<f64>> {
    let (wi, wo) = (src.width(), dst.width());
    let n = items(arg, x, wi)?;
    map_items(n, wo, |i, o| {
        dst.write_quat(src.to_quat(&x[i * wi..(i + 1) * wi])?, o);
        Ok(())
    })
    .map_err(item_err(arg))
}

/// Rotation vectors along trajectories of `t` rows made continuous in time: each row becomes
/// the equivalent vector (θ + 2πn) r̂ nearest the row before it. The rotations are unchanged;
/// |r| may leave [0, π]. This removes the jumps of the canonical form near θ = π, where two
/// nearby rotations have vectors pointing opposite ways.
///
/// Errors: a length that is not a whole number of (t, 3) trajectories, non-finite values.
pub fn rotvec_continuous(arg: &'static str, r: &[f64], t: usize) -> Result<Vec<f64>> {
    let n = items(arg, r, 3)?;
    if t == 0 || !n.is_multiple_of(t) {
        return Err(KinError::shape(
            arg,
            format!("{n} rotation vectors do not split into trajectories of {t}"),
        ));
    }
    for i in 0..n {
        check_finite(&r[3 * i..3 * i + 3]).map_err(|fault| KinError::Item {
            arg,
            index: i,
            fault,
        })?;
    }
    let mut out = r.to_vec();
    for traj in out.chunks_exact_mut(3 * t) {
        for k in 1..t {
            let prev = [traj[3 * k - 3], traj[3 * k - 2], traj[3 * k - 1]];
            let cur = [traj[3 * k], traj[3 * k + 1], traj[3 * k + 2]];
            let theta = norm3(cur);
            if theta == 0.0 {
                continue;
            }
            let axis = scale3(cur, 1.0 / theta);
            let turns = ((dot3(prev, axis) - theta) / TAU).round();
            if turns != 0.0 {
                traj[3 * k..3 * k + 3].copy_from_slice(&scale3(axis, theta + TAU * turns));
            }
        }
    }
    Ok(out)
}
