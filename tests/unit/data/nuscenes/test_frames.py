"""nuScenes frames: the quaternion convention ([w, x, y, z], local -> parent) they rely on."""

from __future__ import annotations

import math

import numpy as np

from pedpnp.core.geometry import Rigid, quaternion_to_matrix


def test_quaternion_to_matrix_wxyz():
    c = math.cos(math.pi / 4)
    rz = quaternion_to_matrix([c, 0.0, 0.0, c])  # +90 deg about z: x -> y
    np.testing.assert_allclose(rz @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)
    rx = quaternion_to_matrix([c, c, 0.0, 0.0])  # +90 deg about x: y -> z
    np.testing.assert_allclose(rx @ [0, 1.0, 0], [0, 0, 1.0], atol=1e-12)
    q = np.random.default_rng(0).normal(size=(5, 4))
    r = quaternion_to_matrix(q)
    np.testing.assert_allclose(
        r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0)


def test_rigid_inverse_and_xy_into_the_local_frame():
    c = math.cos(math.pi / 4)
    pose = Rigid.from_quaternion([c, 0.0, 0.0, c], [10.0, 5.0, 2.0])  # +90 deg yaw at (10, 5, 2)
    p = np.array([[10.0, 6.0, 2.0], [11.0, 5.0, 3.0]])
    np.testing.assert_allclose(pose.apply_inverse(p), [[1, 0, 0], [0, -1, 1]], atol=1e-12)
    np.testing.assert_allclose(pose.inverse().apply(p), pose.apply_inverse(p), atol=1e-12)
    np.testing.assert_allclose(pose.apply(pose.apply_inverse(p)), p, atol=1e-12)
    np.testing.assert_allclose(pose.xy_apply_inverse(p[:, :2]), [[1, 0], [0, -1]], atol=1e-12)
