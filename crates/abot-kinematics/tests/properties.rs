//! Property tests: round trips between representations and through pose deltas.

use abot_kinematics::rotation::{convert, EulerSeq, Repr};
use abot_kinematics::{delta_eef, integrate_deltas, Frame, Mode};
use proptest::prelude::*;

const SEQS: [&str; 12] = [
    "xyz", "xzy", "yxz", "yzx", "zxy", "zyx", "xyx", "xzx", "yxy", "yzy", "zxz", "zyz",
];

fn reprs() -> Vec<Repr> {
    let mut v = vec![
        Repr::Rotvec,
        Repr::QuatXyzw,
        Repr::QuatWxyz,
        Repr::Matrix,
        Repr::Rot6d,
    ];
    for s in SEQS {
        v.push(Repr::Euler(EulerSeq::parse(s).unwrap()));
        v.push(Repr::Euler(EulerSeq::parse(&s.to_uppercase()).unwrap()));
    }
    v
}

/// A rotation vector with θ < π − 1e-6, where the rotation vector is unique.
fn rotvec() -> impl Strategy<Value = [f64; 3]> {
    (
        prop::array::uniform3(-1.0..1.0f64),
        0.0..(std::f64::consts::PI - 1e-6),
    )
        .prop_filter("direction", |(d, _)| {
            d.iter().map(|x| x * x).sum::<f64>() > 1e-6
        })
        .prop_map(|(d, angle)| {
            let n = d.iter().map(|x| x * x).sum::<f64>().sqrt();
            d.map(|x| x / n * angle)
        })
}

fn rotation_distance(a: &[f64], b: &[f64]) -> f64 {
    // Compare through matrices: exact wherever the rotations agree, sign-free at θ = π.
    let ma = convert("a", a, Repr::Rotvec, Repr::Matrix).unwrap();
    let mb = convert("b", b, Repr::Rotvec, Repr::Matrix).unwrap();
    ma.iter()
        .zip(&mb)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn every_repr_round_trips(r in rotvec(), k in 0usize..29) {
        let repr = reprs()[k];
        let x = convert("r", &r, Repr::Rotvec, repr).unwrap();
        let back = convert("x", &x, repr, Repr::Rotvec).unwrap();
        prop_assert!(rotation_distance(&r, &back) < 1e-13, "{repr:?}: {r:?} -> {back:?}");
    }

    #[test]
    fn quaternion_sign_and_scale_do_not_matter(r in rotvec(), s in -30.0..30.0f64) {
        let q = convert("r", &r, Repr::Rotvec, Repr::QuatXyzw).unwrap();
        let scale = if s < 0.0 { -(10f64.powf(-s)) } else { 10f64.powf(s) };
        let scaled: Vec<f64> = q.iter().map(|v| v * scale).collect();
        let back = convert("q", &scaled, Repr::QuatXyzw, Repr::Rotvec).unwrap();
        for (a, b) in r.iter().zip(&back) {
            prop_assert!((a - b).abs() < 1e-13);
        }
    }

    #[test]
    fn integrate_inverts_delta_eef(
        steps in prop::collection::vec((prop::array::uniform3(-0.05..0.05f64), prop::array::uniform3(-0.2..0.2f64)), 1..60),
        frame in prop::bool::ANY,
        chunk in prop::bool::ANY,
    ) {
        let frame = if frame { Frame::Ee } else { Frame::Base };
        let mode = if chunk { Mode::Chunk } else { Mode::Step };
        // Build a trajectory by integrating random step deltas, then recover it.
        let n = steps.len();
        let d: Vec<f64> = steps.iter().flat_map(|(p, r)| p.iter().chain(r).copied().collect::<Vec<_>>()).collect();
        let (pos, rv) = integrate_deltas(&[0.3, -0.1, 0.5], &[0.1, 0.2, -0.3], &d, 1, n, Repr::Rotvec, Frame::Ee, Mode::Step).unwrap();
        let deltas = delta_eef(&pos, &rv, 1, n + 1, Repr::Rotvec, frame, mode).unwrap();
        let (pos2, rv2) = integrate_deltas(&pos[..3], &rv[..3], &deltas, 1, n, Repr::Rotvec, frame, mode).unwrap();
        for (a, b) in pos.iter().zip(&pos2) {
            prop_assert!((a - b).abs() < 1e-12);
        }
        for t in 0..=n {
            prop_assert!(rotation_distance(&rv[3 * t..3 * t + 3], &rv2[3 * t..3 * t + 3]) < 1e-12);
        }
    }
}

/// Distance in units in the last place between two finite doubles of the same sign.
fn ulps(a: f64, b: f64) -> u64 {
    (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
}

#[test]
fn first_quadrant_atan2_is_within_2_ulp() {
    use abot_kinematics::rotation::atan2_first_quadrant as ours;
    // The reduction's seams (tan(π/8), 1), the axes, tiny and huge ratios, then a dense sweep
    // of the angle and random magnitudes.
    let k = std::f64::consts::FRAC_PI_8.tan();
    let mut cases = vec![
        (0.0, 1.0),
        (1.0, 0.0),
        (0.0, 0.0),
        (1.0, 1.0),
        (1e-300, 1.0),
    ];
    for t in [k, 1.0, 1e-8, 1e-170, 1e170] {
        for d in [-2.0, -1.0, 0.0, 1.0, 2.0] {
            let t = f64::from_bits((t.to_bits() as i64 + d as i64) as u64);
            cases.extend([(t, 1.0), (1.0, t), (3.0 * t, 3.0)]);
        }
    }
    let n = 200_000;
    for i in 0..=n {
        let a = std::f64::consts::FRAC_PI_2 * f64::from(i) / f64::from(n);
        let r = 1e-3 + f64::from(i % 997) * 0.37;
        cases.push((r * a.sin(), r * a.cos()));
    }
    for (y, x) in cases {
        let (got, want) = (ours(y, x), y.atan2(x));
        assert!(
            ulps(got, want) <= 2,
            "atan2({y:e}, {x:e}) = {got:e}, want {want:e}"
        );
    }
    assert!(ours(f64::NAN, 1.0).is_nan() && ours(1.0, f64::NAN).is_nan());
}
