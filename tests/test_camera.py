import math

import numpy as np
import pytest

from envs.camera import CameraModel, fold_place_point


def test_pixel_world_round_trip_and_conventions():
    cam = CameraModel(resolution=200, workspace_size=0.33)
    rows, cols = np.meshgrid(np.arange(0, 200, 7.5), np.arange(0, 200, 3.25))
    x, y = cam.pixel_to_world(rows, cols)
    r2, c2 = cam.world_to_pixel(x, y)
    np.testing.assert_allclose(r2, rows, atol=1e-9)
    np.testing.assert_allclose(c2, cols, atol=1e-9)
    # the image centre is the workspace origin; x grows with col, y grows toward the top (smaller rows)
    x0, y0 = cam.pixel_to_world(99.5, 99.5)
    assert abs(x0) < 1e-12 and abs(y0) < 1e-12
    xr, _ = cam.pixel_to_world(99.5, 150)
    _, yu = cam.pixel_to_world(50, 99.5)
    assert xr > 0 and yu > 0
    # corners of the image are the corners of the 0.33 m workspace
    xc, yc = cam.pixel_to_world(-0.5, -0.5)
    assert xc == pytest.approx(-0.165) and yc == pytest.approx(0.165)


def test_fold_angle_convention():
    # angle 0 moves right (+x, +col), pi/2 moves up (+y, -row)
    assert fold_place_point((0, 0), 0.0, 0.1) == pytest.approx((0.1, 0.0))
    assert fold_place_point((0, 0), math.pi / 2, 0.1) == pytest.approx((0.0, 0.1), abs=1e-12)


@pytest.mark.parametrize("bad", [0, 3, 7.5, -10])
def test_camera_rejects_bad_resolution(bad):
    with pytest.raises(ValueError, match="resolution"):
        CameraModel(resolution=bad)
