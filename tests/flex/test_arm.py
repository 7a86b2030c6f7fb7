import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from poseflex_classic.flex.model.arm import ArmConfig, PCCPose, arm_frames, backbone, canonical_array, wrap_angle

ARM = ArmConfig((18.0, 16.0), proximal_length=5.0, tip_length=6.0, radius=2.0)

angle = st.floats(-2.5, 2.5, allow_nan=False)
poses = st.tuples(angle, angle, st.floats(-1.2, 1.2), st.floats(-4.0, 4.0))


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def fk_by_transforms(arm, q, s_values):
    """Independent FK: march homogeneous transforms along the arm in small straight steps of
    exact arcs (the SPEC formula applied in each part's base frame)."""
    bends, yaw, roll = q[:-2], q[-2], q[-1]
    parts = [(arm.proximal_length, 0.0), *list(zip(arm.segment_lengths, bends, strict=False)), (arm.tip_length, 0.0)]
    out = []
    for s in s_values:
        T = np.eye(4)
        rem = s
        for length, th in parts:
            u = min(max(rem, 0.0), length)
            if abs(th) < 1e-4:  # series: the closed form cancels catastrophically here
                d = np.array([u - th**2 * u**3 / (6 * length**2), th * u**2 / (2 * length), 0.0])
            else:
                d = np.array([(length / th) * np.sin(th * u / length), (length / th) * (1 - np.cos(th * u / length)), 0.0])
            if rem <= length:
                out.append(T[:3, :3] @ d + T[:3, 3])
                break
            step = np.eye(4)
            step[:3, :3] = _rot("z", th)
            step[:3, 3] = d
            T = T @ step
            rem -= length
        else:
            out.append(T[:3, 3])
    p = np.array(out)
    e = np.array([np.cos(yaw), 0, np.sin(yaw)])
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    Re = np.eye(3) * np.cos(roll) + np.sin(roll) * ex + (1 - np.cos(roll)) * np.outer(e, e)
    return p @ (Re @ _rot("y", -yaw)).T


def test_straight_arm_is_a_line_of_the_right_length():
    s = np.linspace(0, ARM.length, 50)
    p, t = backbone(ARM, PCCPose((0.0, 0.0), 0.0, 0.0), s)
    np.testing.assert_allclose(p[:, 0], s, atol=1e-12)
    np.testing.assert_allclose(p[:, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(t, np.tile([1.0, 0, 0], (50, 1)), atol=1e-12)
    assert ARM.length == pytest.approx(45.0)


def test_yaw_takes_x_to_e():
    g = 0.3
    p, _t = backbone(ARM, PCCPose((0.0, 0.0), g, 1.234), [ARM.length])
    np.testing.assert_allclose(p[0], ARM.length * np.array([np.cos(g), 0, np.sin(g)]), atol=1e-12)


@settings(max_examples=30)
@given(poses)
def test_matches_independent_transform_chain(q):
    q = np.array(q)
    s = np.linspace(0, ARM.length, 13)
    p, _ = backbone(ARM, q, s)
    np.testing.assert_allclose(p, fk_by_transforms(ARM, q, s), atol=1e-9)


@given(poses)
def test_arc_length_preserved(q):
    s = np.linspace(0, ARM.length, 4001)
    p, _ = backbone(ARM, np.array(q), s)
    chord_sum = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    # chords under-run the arc by at most L * (kappa ds)^2 / 24
    assert chord_sum == pytest.approx(ARM.length, abs=1e-3)


@given(poses)
def test_tangent_is_derivative_and_frames_orthonormal(q):
    s = np.linspace(0.5, ARM.length - 0.5, 37)
    h = 1e-6
    p1, F = arm_frames(ARM, np.array(q), s)
    p2, _ = arm_frames(ARM, np.array(q), s + h)
    np.testing.assert_allclose((p2 - p1) / h, F[:, :, 0], atol=1e-4)
    np.testing.assert_allclose(np.einsum("mji,mjk->mik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-12)
    assert np.allclose(np.linalg.det(F), 1.0)


@given(poses)
def test_tangent_continuous_at_segment_joints(q):
    joints = np.cumsum(ARM.part_lengths)[:-1]
    eps = 1e-7
    _, Fa = arm_frames(ARM, np.array(q), joints - eps)
    _, Fb = arm_frames(ARM, np.array(q), joints + eps)
    np.testing.assert_allclose(Fa[:, :, 0], Fb[:, :, 0], atol=1e-5)


@given(poses)
def test_equivalent_poses_give_the_same_backbone(q):
    pose = PCCPose.from_array(q)
    s = np.linspace(0, ARM.length, 31)
    p1, _ = backbone(ARM, pose, s)
    p2, _ = backbone(ARM, pose.equivalent(), s)
    p3, _ = backbone(ARM, pose.canonical(), s)
    np.testing.assert_allclose(p1, p2, atol=1e-9)
    np.testing.assert_allclose(p1, p3, atol=1e-9)


@given(poses)
def test_canonical_form(q):
    assume(q[0] != 0 or q[1] != 0)  # all bends zero: roll unobservable, no unique form
    c = PCCPose.from_array(q).canonical()
    assert c.bends[0] >= 0 or (c.bends[0] == 0 and c.bends[1] >= 0)
    assert -np.pi < c.roll <= np.pi
    np.testing.assert_allclose(c.canonical().as_array(), c.as_array())
    np.testing.assert_allclose(PCCPose.from_array(q).equivalent().canonical().as_array(), c.as_array(), atol=1e-12)


def test_canonical_uses_first_nonzero_bend():
    c = canonical_array([0.0, -0.4, 0.1, 0.2])
    np.testing.assert_allclose(c, [0.0, 0.4, 0.1, 0.2 + np.pi - 2 * np.pi])


def test_smooth_through_zero_bend():
    s = np.linspace(0, ARM.length, 11)
    ref, _ = backbone(ARM, [0.0, 0.0, 0.2, 0.3], s)
    for th in (1e-12, 1e-8, -1e-8):
        p, _ = backbone(ARM, [th, th, 0.2, 0.3], s)
        assert np.all(np.isfinite(p))
        np.testing.assert_allclose(p, ref, atol=1e-6)
    # the derivative with respect to the bend is finite and continuous at zero
    h = 1e-6
    d0 = (backbone(ARM, [h, 0, 0, 0], s)[0] - backbone(ARM, [-h, 0, 0, 0], s)[0]) / (2 * h)
    d1 = (backbone(ARM, [1e-4 + h, 0, 0, 0], s)[0] - backbone(ARM, [1e-4 - h, 0, 0, 0], s)[0]) / (2 * h)
    assert np.all(np.isfinite(d0))
    np.testing.assert_allclose(d0, d1, atol=0.05)
    assert np.abs(d0).max() > 1.0  # the bend does move the arm


def test_spec_and_shear_agree_to_first_order_in_yaw():
    s = np.linspace(0, ARM.length, 40)
    diffs = []
    for g in (0.02, 0.04):
        a, _ = arm_frames(ARM, [0.5, -0.3, g, 0.7], s)
        b, _ = arm_frames(ARM, [0.5, -0.3, g, 0.7], s, yaw_model="shear")
        diffs.append(np.abs(a - b).max())
    assert diffs[0] < 0.01
    assert diffs[1] / diffs[0] == pytest.approx(4.0, rel=0.1)  # second order


def test_shear_stretches_the_arm():
    s = np.linspace(0, ARM.length, 4001)
    b, _ = arm_frames(ARM, [0.0, 0.0, 0.4, 0.0], s, yaw_model="shear")
    length = np.linalg.norm(np.diff(b, axis=0), axis=1).sum()
    assert length == pytest.approx(ARM.length / np.cos(0.4), rel=1e-6)


def test_batch_equals_loop():
    q = np.array([[0.1, 0.2, 0.0, 1.0], [1.0, -0.5, 0.3, -2.0]])
    s = np.linspace(0, ARM.length, 9)
    pb, fb = arm_frames(ARM, q, s)
    for i in range(2):
        p, f = arm_frames(ARM, q[i], s)
        np.testing.assert_allclose(pb[i], p)
        np.testing.assert_allclose(fb[i], f)


def test_alpha_beta_names_and_wrap():
    p = PCCPose((0.3, -0.2), 0.1, 0.4)
    assert (p.alpha, p.beta, p.gamma, p.delta) == (0.3, -0.2, 0.1, 0.4)
    with pytest.raises(AttributeError):
        _ = PCCPose((0.3,), 0, 0).beta
    assert float(wrap_angle(-np.pi)) == pytest.approx(np.pi)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"segment_lengths": ()}, "segment_lengths"),
        ({"segment_lengths": (1.0, -2.0)}, "segment_lengths"),
        ({"segment_lengths": (1.0,), "radius": 0.0}, "radius"),
        ({"segment_lengths": (1.0,), "tip_length": -1.0}, "tip_length"),
    ],
)
def test_bad_arm_config_names_the_parameter(kwargs, word):
    with pytest.raises(ValueError, match=word):
        ArmConfig(**kwargs)


def test_pose_with_wrong_size_is_rejected():
    with pytest.raises(ValueError, match="n = 2"):
        backbone(ARM, [0.1, 0.2, 0.3])


def test_part_of():
    assert ARM.part_of([0.0, 4.9, 5.1, 23.5, 39.5, 44.9]).tolist() == [0, 0, 1, 2, 3, 3]
