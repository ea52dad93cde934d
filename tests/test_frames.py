import warnings

import numpy as np

from kinofleet.data.frames import quat_to_rpy, rpy_to_quat, world_to_yaw_frame, wrap_angle, yaw_frame_to_world


def _rot(rpy):
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _quat_matrix(q):
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_rpy_quat_round_trip_and_convention():
    rng = np.random.default_rng(0)
    rpy = np.stack([rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.4, 1.4, 200), rng.uniform(-3.1, 3.1, 200)], 1)
    q = rpy_to_quat(rpy)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.allclose(quat_to_rpy(q), rpy, atol=1e-9)
    # the convention is R = Rz(yaw) Ry(pitch) Rx(roll), checked against hand-built matrices
    for i in range(10):
        assert np.allclose(_quat_matrix(q[i]), _rot(rpy[i]), atol=1e-12)


def test_wrap_angle_interval():
    a = np.array([-3 * np.pi, -np.pi, -0.1, 0.0, np.pi, 3 * np.pi, 7.0])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.sin(w), np.sin(a)) and np.allclose(np.cos(w), np.cos(a))
    assert w[1] == np.pi  # -pi maps to +pi: the interval is (-pi, pi]


def test_yaw_frame_round_trip_and_reference():
    rng = np.random.default_rng(1)
    dx, dy, yaw = rng.normal(size=(3, 100))
    bx, by = world_to_yaw_frame(dx, dy, yaw)
    x2, y2 = yaw_frame_to_world(bx, by, yaw)
    assert np.allclose(x2, dx) and np.allclose(y2, dy)
    # a vehicle heading +90 degrees that moves along world +y moves forward in its own frame
    fx, fy = world_to_yaw_frame(np.array([0.0]), np.array([1.0]), np.array([np.pi / 2]))
    assert np.allclose([fx[0], fy[0]], [1.0, 0.0])


def test_known_rotations():
    """Hand-derived: a quarter turn about z; and the 120° turn about (1, 1, 1) (x → y → z → x), which
    is Rz(π/2) · Rx(π/2), quaternion (½, ½, ½, ½)."""
    h = np.sqrt(0.5)
    rpy = np.array(
        [[0.0, 0.0, np.pi / 2], [np.pi / 2, 0.0, 0.0], [0.0, np.pi / 2 - 1e-9, 0.0], [np.pi / 2, 0.0, np.pi / 2]]
    )
    want = np.array([[h, 0, 0, h], [h, h, 0, 0], [h, 0, h, 0], [0.5, 0.5, 0.5, 0.5]])
    np.testing.assert_allclose(rpy_to_quat(rpy), want, atol=1e-9)
    np.testing.assert_allclose(quat_to_rpy(want[[0, 1, 3]]), rpy[[0, 1, 3]], atol=1e-12)
    assert np.allclose(_quat_matrix(want[3]) @ [1, 0, 0], [0, 1, 0]) and np.allclose(
        _quat_matrix(want[3]) @ [0, 1, 0], [0, 0, 1]
    )
    # any scale and sign of the quaternion, and any leading shape
    np.testing.assert_allclose(quat_to_rpy(-3.0 * want[3]), rpy[3], atol=1e-12)
    assert quat_to_rpy(np.tile(want, (2, 1, 1))).shape == (2, 4, 3) and rpy_to_quat(rpy[3]).shape == (4,)


def test_gimbal_lock_is_silent_and_keeps_the_rotation():
    """At pitch = ±π/2 roll and yaw are not separable: the decomposition must still give the same rotation."""
    q = rpy_to_quat(np.array([[0.3, np.pi / 2, -0.4], [0.2, -np.pi / 2, 1.0]]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rpy = quat_to_rpy(q)
    for i in range(2):
        np.testing.assert_allclose(_rot(rpy[i]), _quat_matrix(q[i]), atol=1e-9)
