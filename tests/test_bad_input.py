"""Bad input raises a clear exception (class and key words checked), never a crash or garbage."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import abot_core
from abot.robots import arm_urdf
from abot_core import rotation as R
from abot_core.kinematics import Chain, delta_eef, integrate_deltas, rebase_deltas

ARM = """<robot name="a">
  <link name="base"/><link name="l1"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-1" upper="1"/></joint>
  <joint name="j2" type="continuous"><parent link="l1"/><child link="tip"/>
    <origin xyz="0.2 0 0" rpy="0.1 0.2 0.3"/><axis xyz="0 1 0"/></joint>
</robot>"""


def test_errors_are_value_errors():
    assert issubclass(abot_core.AbotError, ValueError)
    assert issubclass(abot_core.UrdfError, abot_core.AbotError)


def test_wrong_shapes():
    with pytest.raises(
        abot_core.AbotError, match=r"q: expected shape \(\.\.\., 4\) for quaternions, got \(5, 3\)"
    ):
        R.quat_to_rotvec(np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"m: expected shape \(\.\.\., 3, 3\)"):
        R.matrix_to_rotvec(np.zeros((5, 9)))
    with pytest.raises(ValueError, match=r"x: expected shape \(\.\.\., 6\)"):
        R.to_rotvec(np.zeros(4), "rot6d")
    with pytest.raises(ValueError, match="expected shape"):
        R.quat_to_rotvec(np.float64(1.0))


def test_wrong_dtypes_are_type_errors():
    with pytest.raises(TypeError, match="q: expected a float32 or float64 array, got dtype int64"):
        R.quat_to_rotvec(np.zeros((2, 4), dtype=np.int64))
    with pytest.raises(
        TypeError, match="q: expected a float32 or float64 array, got dtype complex128"
    ):
        R.quat_to_rotvec(np.zeros((2, 4), dtype=complex))
    with pytest.raises(TypeError, match="r: expected an array of floats"):
        R.rotvec_to_quat("abc")
    with pytest.raises(TypeError, match="r: expected an array of floats"):
        R.rotvec_to_quat([[1.0, 2.0], [3.0]])


def test_nan_and_inf_name_the_first_bad_index():
    q = np.random.default_rng(0).normal(size=(4, 6, 4))
    q[2, 5, 1] = np.nan
    q[3, 0, 0] = np.inf
    with pytest.raises(ValueError, match=r"q\[2, 5\]: non-finite value NaN at component 1"):
        R.quat_to_rotvec(q)
    r = np.zeros((10, 3))
    r[7, 2] = -np.inf
    with pytest.raises(ValueError, match=r"r\[7\]: non-finite value -inf at component 2"):
        R.rotvec_to_matrix(r)
    # Large batches run in parallel; the reported index is still the first one.
    big = np.zeros((100_000, 3))
    big[[90_000, 12_345, 50_000]] = np.nan
    with pytest.raises(ValueError, match=r"e\[12345\]"):
        R.euler_to_rotvec(big, "xyz")
    # scalar-first: the component is counted as the caller laid it out.
    with pytest.raises(ValueError, match=r"q\[0\]: non-finite value NaN at component 0"):
        R.quat_to_rotvec(np.array([[np.nan, 0, 0, 1.0]]), scalar_first=True)
    with pytest.raises(ValueError, match=r"q\[0\]: non-finite value NaN at component 0"):
        R.quat_to_rotvec(np.array([[np.nan, np.nan, 0, 1.0]]), scalar_first=True)
    with pytest.raises(ValueError, match=r"x\[0\]: non-finite value NaN at component 0"):
        R.to_rotvec(np.array([[np.nan, np.nan, 0, 1.0]]), "quat_wxyz")


def test_overflowing_rotation_vectors():
    with pytest.raises(ValueError, match=r"r\[1\]: the rotation vector's norm overflows"):
        R.rotvec_to_quat(np.array([[0.0, 0, 0], [1.5e308, 1.5e308, 0]]))
    d = np.zeros((3, 6))
    d[2, 3:5] = 1.5e308
    with pytest.raises(ValueError, match=r"deltas\[2\]: the rotation vector's norm overflows"):
        integrate_deltas(np.zeros(3), np.zeros(3), d, repr="rotvec")


def test_zero_norm_quaternion():
    q = np.array([[0, 0, 0, 1.0], [0, 0, 0, 0]])
    with pytest.raises(ValueError, match=r"q\[1\]: zero-norm quaternion"):
        R.quat_to_rotvec(q)


def test_matrices_that_are_not_rotations():
    m = np.tile(np.eye(3), (3, 1, 1))
    m[1] = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(ValueError, match=r"m\[1\]: determinant -1 <= 0"):
        R.matrix_to_rotvec(m)
    with pytest.raises(ValueError, match=r"m\[0\]: determinant 0 <= 0"):
        R.matrix_to_rotvec(np.zeros((1, 3, 3)))


def test_degenerate_rot6d():
    with pytest.raises(
        ValueError, match=r"x\[0\]: degenerate 6-D rotation: the first column is zero"
    ):
        R.rot6d_to_rotvec(np.array([[0, 0, 0, 1.0, 0, 0]]))
    with pytest.raises(ValueError, match="parallel to the first"):
        R.rot6d_to_rotvec(np.array([[1.0, 2, 3, 2, 4, 6]]))


def test_unknown_repr_and_seq():
    with pytest.raises(ValueError, match=r"repr: unknown value \"quat\"; expected 'rotvec'"):
        R.to_rotvec(np.zeros(4), "quat")
    for seq in ["xyy", "xYz", "xy", "abc", "xyzx"]:
        with pytest.raises(ValueError, match=f'seq: unknown value "{seq}"'):
            R.rotvec_to_euler(np.zeros(3), seq)
    with pytest.raises(ValueError, match='repr: unknown value "euler_xxy"'):
        R.from_rotvec(np.zeros(3), "euler_xxy")
    with pytest.raises(ValueError, match="frame: unknown value \"world\"; expected 'ee' or 'base'"):
        delta_eef(np.zeros((2, 3)), np.zeros((2, 3)), repr="rotvec", frame="world")
    with pytest.raises(ValueError, match="mode: unknown value"):
        delta_eef(np.zeros((2, 3)), np.zeros((2, 3)), repr="rotvec", mode="absolute")
    with pytest.raises(ValueError, match="src: unknown value"):
        rebase_deltas(np.zeros((2, 6)), np.zeros((2, 3)), repr="rotvec", src="tool")


def test_pose_shape_mismatches():
    with pytest.raises(ValueError, match=r"rot has leading shape \(2, 5\) but pos has \(2, 6\)"):
        delta_eef(np.zeros((2, 6, 3)), np.zeros((2, 5, 4)), repr="quat_xyzw")
    with pytest.raises(ValueError, match="at least one pose"):
        delta_eef(np.zeros((0, 3)), np.zeros((0, 4)), repr="quat_xyzw")
    with pytest.raises(ValueError, match="deltas has leading shape"):
        integrate_deltas(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((3, 4, 6)), repr="rotvec")
    quat = np.tile([0, 0, 0, 1.0], (2, 6, 1))
    quat[1, 4] = 0
    with pytest.raises(ValueError, match=r"rot\[1, 4\]: zero-norm quaternion"):
        delta_eef(np.zeros((2, 6, 3)), quat, repr="quat_xyzw")
    pos = np.zeros((2, 6, 3))
    pos[0, 3, 2] = np.nan
    with pytest.raises(ValueError, match=r"pos\[0, 3\]: non-finite value NaN at component 2"):
        delta_eef(pos, np.zeros((2, 6, 3)), repr="rotvec")
    d = np.zeros((4, 6))
    d[2, 5] = np.inf
    with pytest.raises(ValueError, match=r"deltas\[2\]: non-finite"):
        integrate_deltas(np.zeros(3), np.zeros(3), d, repr="rotvec")


def test_joint_vectors_of_the_wrong_length_and_nan():
    chain = Chain.from_urdf(ARM, "base", "tip")
    with pytest.raises(
        ValueError,
        match=r'q: expected shape \(\.\.\., 2\) for the 2 joints \["j1", "j2"\], got \(5, 3\)',
    ):
        chain.fk(np.zeros((5, 3)))
    q = np.zeros((3, 2))
    q[1, 1] = np.nan
    with pytest.raises(ValueError, match=r"q\[1\]: non-finite value NaN at component 1"):
        chain.fk_pos_quat(q)
    with pytest.raises(TypeError, match="q: expected a float32 or float64 array"):
        chain.fk(np.zeros((3, 2), dtype=np.int32))


def test_malformed_urdf_names_file_and_element(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text(ARM.replace('type="continuous"', 'type="floating"'))
    with pytest.raises(
        abot_core.UrdfError, match=r"bad\.urdf: joint \"j2\" \(line 5\): floating joints"
    ):
        Chain.from_urdf(bad, "base", "tip")
    with pytest.raises(abot_core.UrdfError, match=r"<string>: document: not well-formed XML"):
        Chain.from_urdf("<robot><link name='a'>", "a", "a")
    with pytest.raises(abot_core.UrdfError, match=r"missing\.urdf: file: cannot read"):
        Chain.from_urdf(tmp_path / "missing.urdf", "base", "tip")
    with pytest.raises(abot_core.UrdfError, match=r"tip_link \"nope\": no such link"):
        Chain.from_urdf(ARM, "base", "nope")
    with pytest.raises(abot_core.UrdfError, match="not connected to base_link"):
        Chain.from_urdf(ARM, "tip", "base")
    with pytest.raises(ValueError, match=r"xyz=\"0.2 0\": expected 3 numbers"):
        Chain.from_urdf(ARM.replace('xyz="0.2 0 0"', 'xyz="0.2 0"'), "base", "tip")
    with pytest.raises(ValueError, match="tcp: expected"):
        Chain.from_urdf(ARM, "base", "tip", tcp=([0, 0], [0, 0, 0]))
    with pytest.raises(TypeError, match="path_or_xml"):
        Chain.from_urdf(42, "base", "tip")
    with pytest.raises(abot_core.UrdfError, match="no movable joint"):
        Chain.from_urdf(ARM, "l1", "l1")
    # XML text with a byte-order mark is still XML, not a path.
    assert Chain.from_urdf("\ufeff" + ARM, "base", "tip").dof == 2


def test_mimic_joint_on_the_chain_is_refused():
    with pytest.raises(ValueError, match="mimic joints on the chain are not supported"):
        Chain.from_urdf(arm_urdf("panda"), "panda_hand", "panda_rightfinger")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_urdf_never_crashes(data):
    """Random edits of a valid URDF either build a chain or raise UrdfError."""
    text = ARM
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(text)))
        j = data.draw(st.integers(i, min(len(text), i + 20)))
        text = (
            text[:i] + data.draw(st.text(alphabet='<>/="0123456789.-e nab', max_size=8)) + text[j:]
        )
    try:
        chain = Chain.from_urdf(
            text if text.lstrip().startswith("<") else "<" + text, "base", "tip"
        )
    except abot_core.UrdfError:
        return
    out = chain.fk(np.zeros((3, chain.dof)))
    assert np.isfinite(out).all()
