"""abot_core.rotation cross-checked against scipy.spatial.transform.Rotation (scipy 1.17).

Tolerance: 1e-12 absolute everywhere; the small-angle cases also check
relative accuracy, since an absolute bar says nothing about a 1e-300 rad rotation.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import abot_core
from abot_core import rotation as R

TOL = 1e-12
SEQS = ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx", "xyx", "xzx", "yxy", "yzy", "zxz", "zyz"]
ALL_SEQS = SEQS + [s.upper() for s in SEQS]
rng = np.random.default_rng(20261212)


def random_rotvecs(n: int, max_angle: float = np.pi - 1e-6) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))


def angle_between(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Largest entry of |R1 − R2|: sign-free at π, and defined for any angle (≈ the angle
    between the rotations when they are close)."""
    m1, m2 = Rotation.from_rotvec(r1).as_matrix(), Rotation.from_rotvec(r2).as_matrix()
    return np.abs(m1 - m2).max(axis=(-2, -1))


def wrapped(a: np.ndarray) -> np.ndarray:
    return np.abs((a + np.pi) % (2 * np.pi) - np.pi)


# --- random inputs -----------------------------------------------------------------------------


def test_quat_to_rotvec_random():
    q = rng.normal(size=(10_000, 4))
    assert np.abs(R.quat_to_rotvec(q) - Rotation.from_quat(q).as_rotvec()).max() <= TOL
    wxyz = q[:, [3, 0, 1, 2]]
    assert np.abs(R.quat_to_rotvec(wxyz, scalar_first=True) - R.quat_to_rotvec(q)).max() == 0


def test_rotvec_to_quat_random():
    r = random_rotvecs(10_000, max_angle=3 * np.pi)  # beyond π too: scipy returns w < 0 there
    assert np.abs(R.rotvec_to_quat(r) - Rotation.from_rotvec(r).as_quat()).max() <= TOL
    assert (
        np.abs(
            R.rotvec_to_quat(r, scalar_first=True)
            - Rotation.from_rotvec(r).as_quat(scalar_first=True)
        ).max()
        <= TOL
    )


def test_matrix_round_trip_random():
    r = random_rotvecs(10_000)
    m = Rotation.from_rotvec(r).as_matrix()
    assert np.abs(R.rotvec_to_matrix(r) - m).max() <= TOL
    assert np.abs(R.matrix_to_rotvec(m) - Rotation.from_matrix(m).as_rotvec()).max() <= TOL


@pytest.mark.parametrize("seq", ALL_SEQS)
def test_euler_random(seq):
    r = random_rotvecs(5_000)
    e = Rotation.from_rotvec(r).as_euler(seq)
    assert wrapped(R.rotvec_to_euler(r, seq) - e).max() <= TOL
    e_any = rng.uniform(-2 * np.pi, 2 * np.pi, size=(5_000, 3))
    expected = Rotation.from_euler(seq, e_any).as_rotvec()
    assert np.abs(R.euler_to_rotvec(e_any, seq) - expected).max() <= TOL


def test_rot6d_random():
    r = random_rotvecs(10_000)
    m = Rotation.from_rotvec(r).as_matrix()
    six = R.rotvec_to_rot6d(r)
    assert np.abs(six - np.concatenate([m[:, :, 0], m[:, :, 1]], axis=1)).max() <= TOL
    assert np.abs(R.rot6d_to_rotvec(six) - r).max() <= TOL


def gram_schmidt(x: np.ndarray) -> np.ndarray:
    """Independent numpy Gram–Schmidt of 6-D rotations, to matrices (N, 3, 3)."""
    a1, a2 = x[:, :3], x[:, 3:]
    b1 = a1 / np.linalg.norm(a1, axis=1, keepdims=True)
    u = a2 - np.sum(b1 * a2, axis=1, keepdims=True) * b1
    b2 = u / np.linalg.norm(u, axis=1, keepdims=True)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=2)


def test_rot6d_gram_schmidt_on_raw_network_outputs():
    x = rng.normal(size=(10_000, 6)) * rng.uniform(0.01, 100, size=(10_000, 1))
    expected = Rotation.from_matrix(gram_schmidt(x)).as_rotvec()
    assert np.abs(R.rot6d_to_rotvec(x) - expected).max() <= TOL


@pytest.mark.parametrize(
    "repr_,to_scipy",
    [
        ("rotvec", lambda rot: rot.as_rotvec()),
        ("quat_xyzw", lambda rot: rot.as_quat()),
        ("quat_wxyz", lambda rot: rot.as_quat(scalar_first=True)),
        ("matrix", lambda rot: rot.as_matrix()),
        ("euler_xyz", lambda rot: rot.as_euler("xyz")),
        ("euler_ZYX", lambda rot: rot.as_euler("ZYX")),
        ("euler_zxz", lambda rot: rot.as_euler("zxz")),
    ],
)
def test_dispatchers(repr_, to_scipy):
    r = random_rotvecs(2_000)
    native = to_scipy(Rotation.from_rotvec(r))
    out = R.from_rotvec(r, repr_)
    diff = out - native
    if repr_.startswith("euler"):
        diff = wrapped(diff)
    assert np.abs(diff).max() <= TOL
    assert np.abs(R.to_rotvec(native, repr_) - r).max() <= TOL


def test_dispatcher_rot6d_matches_the_named_function():
    r = random_rotvecs(100)
    assert np.array_equal(R.from_rotvec(r, "rot6d"), R.rotvec_to_rot6d(r))
    six = R.rotvec_to_rot6d(r)
    assert np.array_equal(R.to_rotvec(six, "rot6d"), R.rot6d_to_rotvec(six))


# --- named edge cases --------------------------------------------------------------------------


def test_identity_and_tiny_angles():
    assert np.array_equal(R.quat_to_rotvec(np.array([0.0, 0, 0, 1])), np.zeros(3))
    assert np.array_equal(R.rotvec_to_quat(np.zeros(3)), np.array([0.0, 0, 0, 1]))
    angles = np.logspace(-300, -4, 400)
    axis = rng.normal(size=(400, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    r = axis * angles[:, None]
    q = Rotation.from_rotvec(r).as_quat()
    ours_q = R.rotvec_to_quat(r)
    assert np.abs(ours_q - q).max() <= TOL
    back = R.quat_to_rotvec(ours_q)
    assert np.abs(back - Rotation.from_quat(q).as_rotvec()).max() <= TOL
    # Relative accuracy is kept down to 1e-300 (the naive acos formula loses it below 1e-8).
    rel = np.linalg.norm(back - r, axis=1) / angles
    assert rel.max() <= 1e-14
    m = Rotation.from_rotvec(r).as_matrix()
    assert np.abs(R.matrix_to_rotvec(m) - Rotation.from_matrix(m).as_rotvec()).max() <= TOL


def test_angles_near_pi():
    axis = rng.normal(size=(500, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    theta = np.pi - np.logspace(-9, -3, 500)
    r = axis * theta[:, None]
    for x, repr_ in [
        (Rotation.from_rotvec(r).as_quat(), "quat_xyzw"),
        (Rotation.from_rotvec(r).as_matrix(), "matrix"),
    ]:
        ours = R.to_rotvec(x, repr_)
        peer = (
            Rotation.from_quat(x).as_rotvec()
            if repr_ == "quat_xyzw"
            else (Rotation.from_matrix(x).as_rotvec())
        )
        assert np.abs(ours - peer).max() <= TOL
        assert np.abs(ours - r).max() <= 1e-9  # and both are close to the truth


def test_exactly_pi_up_to_sign():
    axis = rng.normal(size=(500, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    r = axis * np.pi
    for x, repr_ in [
        (np.concatenate([axis, np.zeros((500, 1))], axis=1), "quat_xyzw"),
        (Rotation.from_rotvec(r).as_matrix(), "matrix"),
    ]:
        ours = R.to_rotvec(x, repr_)
        assert np.abs(np.linalg.norm(ours, axis=1) - np.pi).max() <= TOL
        err = np.minimum(np.abs(ours - r).max(axis=1), np.abs(ours + r).max(axis=1))
        assert err.max() <= TOL


def test_q_and_minus_q_and_non_unit():
    q = rng.normal(size=(5_000, 4))
    expected = Rotation.from_quat(q).as_rotvec()
    assert np.abs(R.quat_to_rotvec(-q) - expected).max() <= TOL
    for scale in [1e-150, 1e-8, 3.7, 1e8, 1e150]:
        assert np.abs(R.quat_to_rotvec(q * scale) - expected).max() <= TOL
    # w == 0 exactly: canonical sign decided by the first non-zero component, as scipy.
    q0 = np.array([[-1.0, 2.0, 0.5, 0.0], [0.0, -1.0, 3.0, 0.0], [0.0, 0.0, -2.0, 0.0]])
    assert np.abs(R.quat_to_rotvec(q0) - Rotation.from_quat(q0).as_rotvec()).max() <= TOL


@pytest.mark.parametrize("seq", ALL_SEQS)
def test_gimbal_lock_compare_matrices(seq):
    symmetric = seq[0].lower() == seq[2].lower()
    singular = [0.0, np.pi] if symmetric else [-np.pi / 2, np.pi / 2]
    e = rng.uniform(-np.pi, np.pi, size=(400, 3))
    offsets = np.concatenate([np.zeros(100), rng.choice([-1, 1], 300) * np.logspace(-12, -5, 300)])
    middle = np.repeat(singular, 200) + np.tile(offsets, 2)[:400]
    if symmetric:
        middle = np.abs(middle)
    e[:, 1] = middle
    r = Rotation.from_euler(seq, e).as_rotvec()
    ours = R.rotvec_to_euler(r, seq)
    ours_m = Rotation.from_euler(seq, ours).as_matrix()
    assert np.abs(ours_m - Rotation.from_rotvec(r).as_matrix()).max() <= TOL
    assert angle_between(R.euler_to_rotvec(ours, seq), r).max() <= TOL


@pytest.mark.parametrize("seq", ["zxz", "ZXZ", "xyx", "YZY"])
def test_exact_gimbal_lock_uses_scipy_convention(seq):
    """A rotation about the first axis of a symmetric sequence is exactly degenerate: the third
    angle is 0 and the first carries the whole rotation, as scipy returns it (scipy warns)."""
    axis = "xyz".index(seq[0].lower())
    r = np.zeros((3, 3))
    r[:, axis] = [0.7, -2.0, 3.0]
    ours = R.rotvec_to_euler(r, seq)
    with pytest.warns(UserWarning, match="Gimbal lock"):
        peer = Rotation.from_rotvec(r).as_euler(seq)
    assert np.abs(ours - peer).max() <= TOL
    assert (ours[:, 1:] == 0).all()


def test_nearly_orthonormal_matrices_are_projected_like_scipy():
    r = random_rotvecs(5_000)
    m = Rotation.from_rotvec(r).as_matrix()
    for noise in [1e-14, 1e-9, 1e-6, 1e-3]:
        noisy = m + rng.normal(scale=noise, size=m.shape)
        assert (
            np.abs(R.matrix_to_rotvec(noisy) - Rotation.from_matrix(noisy).as_rotvec()).max() <= TOL
        )
    # Far from orthonormal but det > 0: still the nearest rotation (polar factor).
    skewed = m @ np.diag([1.0, 2.0, 0.5])
    assert (
        np.abs(R.matrix_to_rotvec(skewed) - Rotation.from_matrix(skewed).as_rotvec()).max() <= TOL
    )


# --- arrays: dtypes, layouts, shapes -----------------------------------------------------------


def test_dtypes_layouts_and_leading_dims():
    q64 = rng.normal(size=(2, 3, 5, 4))
    expected = Rotation.from_quat(q64.reshape(-1, 4)).as_rotvec().reshape(2, 3, 5, 3)
    out = R.quat_to_rotvec(q64)
    assert out.shape == (2, 3, 5, 3) and out.dtype == np.float64
    assert np.abs(out - expected).max() <= TOL

    out32 = R.quat_to_rotvec(q64.astype(np.float32))
    assert out32.dtype == np.float32
    exp32 = Rotation.from_quat(q64.astype(np.float32).astype(np.float64).reshape(-1, 4))
    assert np.abs(out32 - exp32.as_rotvec().reshape(2, 3, 5, 3)).max() <= 1e-6

    strided = np.asfortranarray(q64)[:, ::2]
    assert not strided.flags.c_contiguous
    assert np.abs(R.quat_to_rotvec(strided) - expected[:, ::2]).max() <= TOL

    ro = q64.copy()
    ro.flags.writeable = False
    assert np.array_equal(R.quat_to_rotvec(ro), out)

    single = R.quat_to_rotvec(q64[0, 0, 0])
    assert single.shape == (3,)
    assert R.quat_to_rotvec(np.zeros((0, 4))).shape == (0, 3)
    assert R.rotvec_to_matrix(np.zeros((2, 0, 3))).shape == (2, 0, 3, 3)
    assert np.array_equal(R.quat_to_rotvec([[0.0, 0.0, 0.0, 1.0]]), np.zeros((1, 3)))


def test_inputs_are_never_modified():
    q = rng.normal(size=(100, 4))
    before = q.copy()
    R.quat_to_rotvec(q)
    R.to_rotvec(q, "quat_wxyz")
    assert np.array_equal(q, before)


def test_results_do_not_depend_on_threads():
    import abot_core

    q = rng.normal(size=(200_000, 4))
    par = R.quat_to_rotvec(q)
    abot_core.set_parallelism(False)
    try:
        seq = R.quat_to_rotvec(q)
    finally:
        abot_core.set_parallelism(True)
    assert np.array_equal(par, seq)


# --- properties --------------------------------------------------------------------------------

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
REPRS = ["rotvec", "quat_xyzw", "quat_wxyz", "matrix", "rot6d"] + [f"euler_{s}" for s in ALL_SEQS]


@settings(max_examples=300, deadline=None)
@given(st.lists(finite, min_size=3, max_size=3), st.sampled_from(REPRS))
def test_every_repr_round_trips(v, repr_):
    r = np.array(v)
    back = R.to_rotvec(R.from_rotvec(r, repr_), repr_)
    assert angle_between(r, back) <= 1e-11


@settings(max_examples=300, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-6))
def test_quat_to_rotvec_matches_scipy_property(v):
    q = np.array(v)
    ours = R.quat_to_rotvec(q)
    peer = Rotation.from_quat(q).as_rotvec()
    if abs(np.linalg.norm(peer) - np.pi) < 1e-9:
        assert angle_between(ours, peer) <= TOL
    else:
        assert np.abs(ours - peer).max() <= TOL


def test_extreme_matrix_scales_give_the_rotation():
    m = Rotation.from_rotvec(random_rotvecs(100)).as_matrix()
    for scale in [1e-200, 1e160, 1e300]:
        assert (
            np.abs(R.matrix_to_rotvec(m * scale) - Rotation.from_matrix(m).as_rotvec()).max() <= TOL
        )
    assert np.array_equal(R.matrix_to_rotvec(np.eye(3) * 1e300), np.zeros(3))


def test_other_float_layouts_are_converted():
    q = rng.normal(size=(50, 4))
    expected = R.quat_to_rotvec(q)
    assert np.abs(R.quat_to_rotvec(q.astype(">f8")) - expected).max() == 0
    assert R.quat_to_rotvec(q.astype(">f8")).dtype == np.float64
    half = q.astype(np.float16)
    assert np.abs(R.quat_to_rotvec(half) - R.quat_to_rotvec(half.astype(np.float64))).max() == 0
    view = np.broadcast_to(q[0], (1000, 4))
    assert np.array_equal(R.quat_to_rotvec(view), np.tile(expected[0], (1000, 1)))


def test_rotvec_continuous_removes_flips_near_pi_and_keeps_the_rotations():
    from abot_core.rotation import rotvec_continuous

    rng = np.random.default_rng(21)
    # A smooth trajectory that wanders across theta = pi about x (LIBERO's gripper-down pose).
    t = np.linspace(0, 1, 400)
    wobble = np.column_stack([0.2 * np.sin(9 * t), 0.15 * np.cos(7 * t), 0.1 * np.sin(5 * t)])
    rots = Rotation.from_euler("x", np.pi) * Rotation.from_rotvec(wobble)
    canonical = rots.as_rotvec()
    assert np.linalg.norm(np.diff(canonical, axis=0), axis=1).max() > 5  # scipy's form flips
    c = rotvec_continuous(canonical)
    assert np.linalg.norm(np.diff(c, axis=0), axis=1).max() < 0.05
    # scipy: the same rotations, to round-off.
    assert (Rotation.from_rotvec(c) * rots.inv()).magnitude().max() <= 1e-12
    assert np.array_equal(c[0], canonical[0])  # the first row is kept
    far = Rotation.from_rotvec(rng.normal(0, 0.3, (50, 3))).as_rotvec()
    assert np.array_equal(rotvec_continuous(far), far)  # nothing to do away from pi
    batch = np.stack([canonical, canonical[::-1]])
    assert np.array_equal(rotvec_continuous(batch)[0], c)
    assert rotvec_continuous(canonical.astype(np.float32)).dtype == np.float32
    bad = canonical.copy()
    bad[7, 1] = np.nan
    with pytest.raises(abot_core.AbotError, match=r"r\[7\]: non-finite value NaN at component 1"):
        rotvec_continuous(bad)
    with pytest.raises(abot_core.AbotError, match=r"expected shape \(\.\.\., T, 3\)"):
        rotvec_continuous(np.zeros(3))
