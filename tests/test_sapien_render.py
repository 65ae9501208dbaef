"""SAPIEN's RGB-D rendering of the bench against the ray-caster on the same scene.

It needs a Vulkan device (a GPU, or Mesa >= 25 lavapipe on a CPU: hardware.md); without one the
render test is skipped with the reason, and the device probe itself is tested to answer "no"
(not crash or hang) in an environment without a Vulkan driver, as CI has it."""

from __future__ import annotations

import numpy as np
import pytest

from hardware import render
from hardware.render import DepthNoise, d435_color_intrinsics
from hardware.twin import SimCamera, build_sim_bench
from sim import scene as sim_scene


def test_probe_says_no_without_a_vulkan_driver(monkeypatch):
    for var in ("VK_ICD_FILENAMES", "VK_DRIVER_FILES"):  # the loader then finds no driver at all
        monkeypatch.setenv(var, "/nonexistent/no_icd.json")
    ok, reason = sim_scene.render_device_status.__wrapped__()
    assert not ok
    assert "no Vulkan device" in reason and "mesa-vulkan-drivers" in reason


def test_probe_that_hangs_times_out(monkeypatch):
    monkeypatch.setattr(sim_scene, "_PROBE", "import time; time.sleep(30)")
    ok, reason = sim_scene.render_device_status.__wrapped__(timeout_s=0.5)
    assert not ok and "did not answer" in reason


def test_rendering_without_a_device_says_what_it_needs():
    scene = sim_scene.BenchScene("G20", render=False)
    with pytest.raises(RuntimeError, match="Vulkan"):
        scene.render_rgbd(scene.T_base_cam, d435_color_intrinsics(64, 48))


@pytest.fixture(scope="module")
def rendered():
    ok, reason = sim_scene.render_device_status()
    if not ok:
        pytest.skip(reason)
    bench = build_sim_bench(None, "G20")
    k = d435_color_intrinsics(320, 240)
    cam = SimCamera(bench.world, k, noise=None)
    scene = bench.world.scene
    bgr, depth, cos_incidence = scene.render_rgbd(cam.T_base_cam, k)  # the first frame compiles shaders
    objects = cam.objects()
    ray = render.Renderer(objects).render(k, cam.T_base_cam, noise=None, rng=np.random.default_rng(0))
    seg = np.asarray(scene._camera.get_picture("Segmentation"))[..., 1]  # per-pixel entity id
    ids = {e.name: e.per_scene_id for e in scene.scene.entities}
    names = [o.name for o in objects]
    masks = {n: (seg == ids[n]) & (ray.object_index == names.index(n)) for n in ("table", "cube")}
    return {"bench": bench, "cam": cam, "k": k, "bgr": bgr, "depth": depth, "cos": cos_incidence, "ray": ray,
            "seg": seg, "ids": ids, "names": names, "masks": masks}


def test_sapien_depth_and_silhouette_match_the_ray_caster(rendered):
    r = rendered
    for name, m in r["masks"].items():
        assert m.sum() > (300 if name == "cube" else 10000), name
        err_mm = 1000 * np.abs(r["depth"][m] - r["ray"].depth_true_m[m])
        assert np.percentile(err_mm, 99) < 1.0, (name, np.percentile(err_mm, 99))
    sapien_cube = r["seg"] == r["ids"]["cube"]
    ray_cube = r["ray"].object_index == r["names"].index("cube")
    iou = (sapien_cube & ray_cube).sum() / (sapien_cube | ray_cube).sum()
    assert iou > 0.97, iou  # the same pixels: the intrinsics (half-pixel convention) agree


def test_sapien_depth_puts_the_cube_top_and_table_where_they_are(rendered):
    r, k = rendered, rendered["k"]
    T = r["cam"].T_base_cam
    rays = render.pixel_rays(k).reshape(k.height, k.width, 3)
    z_base_mm = 1000 * (np.einsum("hwj,ij->hwi", rays * r["depth"][..., None], T[:3, :3]) + T[:3, 3])[..., 2]
    table = r["masks"]["table"]
    assert np.percentile(np.abs(z_base_mm[table]), 99) < 1.0  # the table top is z = 0
    top = r["masks"]["cube"] & (np.abs(z_base_mm - 50.0) < 5.0)
    assert top.sum() > 100
    assert abs(np.median(z_base_mm[top]) - 50.0) < 0.5  # the 50 mm cube's top face
    # incidence: the table's normal is the base's z
    ray_base = np.einsum("hwj,ij->hwi", rays, T[:3, :3])
    cos_true = np.abs(ray_base[..., 2]) / np.linalg.norm(ray_base, axis=-1)
    assert np.percentile(np.abs(r["cos"][table] - cos_true[table]), 99) < 0.01


def test_sapien_colours_are_plausible(rendered):
    r = rendered
    cube, table = (np.median(r["bgr"][r["masks"][n]].astype(float), axis=0) for n in ("cube", "table"))
    assert np.all(cube > 90) and np.ptp(cube) < 40  # pale, lit silicone
    assert table[2] > table[0] + 5  # the table is brownish (red above blue, BGR)
    assert np.ptp(r["bgr"].reshape(-1, 3).mean(axis=1)) > 30  # not a blank image


def test_sim_camera_frame_through_sapien_with_d435_noise(rendered):
    bench, k = rendered["bench"], rendered["k"]
    cam = SimCamera(bench.world, k, noise=DepthNoise())
    assert cam.use_sapien
    frame = cam.frame()
    valid = frame.depth_m > 0
    table = rendered["masks"]["table"]
    assert 0.5 < valid[table].mean() < 0.999  # dropouts, grazing and edge holes, but mostly valid
    d = frame.depth_m[valid]
    assert np.allclose(d, np.round(d / 0.001) * 0.001, atol=1e-6)  # the z16 stream's 1 mm unit
    err = (frame.depth_m - rendered["depth"])[valid & table]
    assert 0.0002 < err.std() < 0.01  # D435-like noise (~1 mm at 0.5 m), not none
