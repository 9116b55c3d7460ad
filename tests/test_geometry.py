"""Round trips of the conventions in ecsv_recon.geometry and the rig."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ecsv_recon.errors import InputError
from ecsv_recon.geometry import (
    backproject, depth_to_disparity, disparity_to_depth, invert_pose, is_rigid, make_pose,
    project, relative_pose, transform_points,
)
from ecsv_recon.rig import StereoRig


def _random_pose(rng):
    return make_pose(Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(), rng.normal(size=3) * 5)


def test_backproject_project_round_trip():
    K = np.array([[500.0, 0.5, 319.5], [0, 480.0, 239.5], [0, 0, 1]])
    depth = np.random.default_rng(0).uniform(0.5, 50, (48, 64))
    pts = backproject(depth, K)
    uv, z = project(pts, K)
    v, u = np.mgrid[0:48, 0:64]
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)
    np.testing.assert_allclose(z, depth)


def test_principal_point_pixel_maps_to_optical_axis():
    K = np.array([[100.0, 0, 2.0], [0, 100.0, 3.0], [0, 0, 1]])
    pts = backproject(np.full((5, 5), 7.0), K)
    np.testing.assert_allclose(pts[3, 2], [0, 0, 7.0])  # row v=3, column u=2


def test_pose_inverse_and_relative():
    rng = np.random.default_rng(1)
    T_wa, T_wb = _random_pose(rng), _random_pose(rng)
    np.testing.assert_allclose(invert_pose(T_wa) @ T_wa, np.eye(4), atol=1e-12)
    T_ab = relative_pose(T_wa, T_wb)
    x_b = rng.normal(size=(10, 3))
    # a point in b, mapped to world via b, equals the point mapped to a then to world
    np.testing.assert_allclose(transform_points(T_wb, x_b), transform_points(T_wa, transform_points(T_ab, x_b)), atol=1e-9)
    stack = np.stack([T_wa, T_wb])
    np.testing.assert_allclose(invert_pose(stack)[1], invert_pose(T_wb))
    assert is_rigid(T_wa) and not is_rigid(T_wa * 1.1)


def test_depth_disparity_round_trip():
    d = np.array([[0.0, 1.0, 50.0, np.nan]], dtype=np.float32)
    depth = disparity_to_depth(d, 700.0, 0.5)
    np.testing.assert_allclose(depth[0, 1:3], [350.0, 7.0])
    assert depth[0, 0] == 0 and depth[0, 3] == 0
    np.testing.assert_allclose(depth_to_disparity(depth, 700.0, 0.5), np.nan_to_num(d), rtol=1e-6)


def test_rig_scaling_keeps_pixel_centres():
    rig = StereoRig.rectified_pair(700, 700, 599.5, 179.5, 0.54, 1200, 360)
    half = rig.scaled(600, 180)
    # the image centre stays the image centre under the pixel-centre convention
    assert half.K_left[0, 2] == pytest.approx(299.5)
    assert half.K_left[1, 2] == pytest.approx(89.5)
    assert half.focal == pytest.approx(350)
    assert half.baseline == pytest.approx(0.54)


def test_rig_yaml_round_trip(tmp_path):
    R = Rotation.from_euler("xyz", [0.5, -1.0, 0.3], degrees=True).as_matrix()
    rig = StereoRig(np.array([[400.0, 0, 160], [0, 410, 120], [0, 0, 1]]),
                    np.array([[405.0, 0, 158], [0, 405, 121], [0, 0, 1]]), 320, 240,
                    make_pose(R, [-0.12, 0.001, 0.002]), np.array([-0.2, 0.05, 0, 0]), np.zeros(4), rectified=False)
    rig.save(tmp_path / "rig.yaml")
    back = StereoRig.load(tmp_path / "rig.yaml")
    np.testing.assert_allclose(back.T_rl, rig.T_rl)
    np.testing.assert_allclose(back.K_right, rig.K_right)
    np.testing.assert_allclose(back.dist_left, rig.dist_left)
    assert back.rectified is False and back.baseline == pytest.approx(rig.baseline)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(baseline=0.0), "baseline"),
        (dict(fx=-5.0), "focal length must be positive"),
        (dict(fx=float("nan")), "finite"),
        (dict(baseline=-0.5), "swapped"),
    ],
)
def test_rig_validation(kwargs, message):
    args = dict(fx=500.0, fy=500.0, cx=100.0, cy=80.0, baseline=0.3, width=200, height=160) | kwargs
    with pytest.raises(InputError, match=message):
        StereoRig.rectified_pair(**args).validate("calib.txt")


def test_rectified_rig_with_unequal_intrinsics_is_refused():
    """``D = f B / d`` holds only when both views share K; a right cx 20 px off would put a
    point at 6 m at 2 m without a word."""
    rig = StereoRig.rectified_pair(500.0, 500.0, 100.0, 80.0, 0.3, 200, 160)
    K_right = rig.K_right.copy()
    K_right[0, 2] -= 20.0
    with pytest.raises(InputError, match="same left and right intrinsics.*rectified: false"):
        replace(rig, K_right=K_right).validate("rig.yaml")
    replace(rig, K_right=K_right, rectified=False).validate("rig.yaml")  # a raw pair may differ


def test_resize_nearest_samples_at_pixel_centres():
    from ecsv_recon.geometry import resize_nearest

    src = np.arange(12 * 9, dtype=np.float32).reshape(9, 12)
    out = resize_nearest(src, (4, 3))  # factor 3: target centre u=0 -> source 1.0
    np.testing.assert_array_equal(out, src[np.ix_([1, 4, 7], [1, 4, 7, 10])])
    np.testing.assert_array_equal(resize_nearest(src, (12, 9)), src)
    up = resize_nearest(src[:2, :2], (4, 4))  # factor 0.5: each source pixel covers 2x2
    np.testing.assert_array_equal(up, np.kron(src[:2, :2], np.ones((2, 2), np.float32)))


def test_a_distortion_vector_of_a_length_opencv_does_not_know_is_refused():
    """OpenCV takes 4, 5, 8, 12 or 14 coefficients; 3 (k1, k2, k3 without the tangential pair,
    a common slip) would otherwise fail deep inside the rectification with an OpenCV assertion."""
    rig = StereoRig.rectified_pair(500.0, 500.0, 100.0, 80.0, 0.3, 200, 160)
    raw = replace(rig, dist_left=np.array([-0.1, 0.01, 0.0]), rectified=False)
    with pytest.raises(InputError, match=r"left.dist must be a flat list of 4, 5, 8, 12 or 14 numbers .*not 3"):
        raw.validate("rig.yaml")
    replace(rig, dist_left=np.array([-0.1, 0.01, 0.0, 0.0]), rectified=False).validate("rig.yaml")
