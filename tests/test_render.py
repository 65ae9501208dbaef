"""The ray-cast renderer: exact geometry without noise, the D435 noise model's statistics,
and the image-window shortcut giving the same image as casting every pixel."""

import numpy as np

from hardware import render
from hardware.handeye import BoardSpec
from hardware.interfaces import Intrinsics

K = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)


def top_down(height_m):
    """A camera straight above the origin, image x along world x."""
    return render.look_at([0.0, 0.0, height_m], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))


def test_depth_is_exact_without_noise():
    T_cube = np.eye(4)
    T_cube[:3, 3] = [0.0, 0.0, 0.025]
    out = render.Renderer([render.table(), render.cube(T_cube)]).render(K, top_down(0.6), rng=np.random.default_rng(0))
    d = out.frame.depth_m
    assert np.isclose(d[119, 159], 0.6 - 0.05, atol=1e-6)  # the cube's top face
    assert np.isclose(d[5, 5], 0.6, atol=1e-6)  # the table
    # The top face spans 0.05 m * 300 px / 0.55 m = 27.3 px around the centre.
    cube_cols = np.flatnonzero(out.object_index[119] == 1)
    assert abs(len(cube_cols) - 0.05 * 300 / 0.55) <= 1.5
    assert out.frame.color_bgr.shape == (240, 320, 3) and out.frame.depth_m.dtype == np.float32


def test_noise_grows_with_z_squared_and_is_quantised():
    rng = np.random.default_rng(1)
    noise = render.DepthNoise()
    for z in (0.5, 1.0):
        out = render.Renderer([render.table(3.0)]).render(K, top_down(z), noise=noise, rng=rng)
        d = out.frame.depth_m
        valid = d > 0
        assert 0.005 < 1 - valid.mean() < 0.05  # random dropouts, no edges in view
        err = d[valid] - z
        expected = np.hypot(noise.sigma_per_m2 * z ** 2, 0.001 / np.sqrt(12))  # with quantisation
        assert abs(err.std() / expected - 1) < 0.15, (z, err.std(), expected)
        assert abs(err.mean()) < 2e-4
        assert np.allclose(d[valid] / 0.001, np.round(d[valid] / 0.001), atol=1e-3)
    close = render.Renderer([render.table()]).render(K, top_down(0.2), noise=noise, rng=rng)
    assert not close.frame.depth_m.any()  # under the D435's minimum range


def test_image_window_matches_casting_every_pixel():
    spec = BoardSpec()
    T = np.eye(4)
    T[:3, 3] = [-0.07, -0.05, 0.5]
    board = spec.scene_object(T)
    behind = render.box("behind", (0.01, 0.01, 0.01), _at(0, 0, -1.0))  # forces the whole image
    a = render.Renderer([board]).render(K, np.eye(4), color_noise=0.0, supersample=2)
    b = render.Renderer([board, behind]).render(K, np.eye(4), color_noise=0.0, supersample=2)  # full image
    assert np.array_equal(a.frame.depth_m, b.frame.depth_m)
    assert np.array_equal(a.frame.color_bgr, b.frame.color_bgr)
    assert (a.frame.depth_m > 0).mean() < 0.5  # the window really is smaller than the image


def _at(x, y, z):
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T
