"""Depth -> point cloud geometry, against what MuJoCo itself says about the scene."""

import mujoco
import numpy as np
import pytest

from lerobot_sodp.envs.pointcloud import (
    DepthPointCloudCamera,
    camera_to_world,
    crop_mask,
    depth_to_camera_points,
    depth_to_world_points,
    farthest_point_sample,
    focal_length_px,
)

# A tilted camera looking at a small sphere and a box resting on a floor, all at known world positions.
SPHERE_POS = np.array([0.05, 0.10, 0.06])
SPHERE_R = 0.03
BOX_POS = np.array([-0.12, 0.0, 0.04])
BOX_HALF = np.array([0.04, 0.04, 0.04])
SCENE = f"""
<mujoco>
  <visual><global offwidth="256" offheight="256"/></visual>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.01" rgba="0.5 0.5 0.5 1"/>
    <geom name="sphere" type="sphere" pos="{" ".join(map(str, SPHERE_POS))}" size="{SPHERE_R}"
          rgba="1 0 0 1"/>
    <geom name="box" type="box" pos="{" ".join(map(str, BOX_POS))}" size="{" ".join(map(str, BOX_HALF))}"
          rgba="0 0 1 1"/>
    <camera name="cam" pos="0.1 -0.6 0.5" xyaxes="1 0.15 0 -0.05 0.6 0.8" fovy="50"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    camera = DepthPointCloudCamera(model, "cam", width=128, height=96, n_points=256)
    yield model, data, camera
    camera.close()


def _segmentation(model, data, camera: str, width: int, height: int) -> np.ndarray:
    renderer = mujoco.Renderer(model, height=height, width=width)
    try:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera=camera)
        return renderer.render()[..., 0].reshape(-1)  # geom id per pixel, -1 for background
    finally:
        renderer.close()


def test_camera_frame_points_of_a_flat_depth_image():
    depth = np.full((4, 6), 2.0, dtype=np.float32)
    pts = depth_to_camera_points(depth, fovy_deg=90.0).reshape(4, 6, 3)
    f = focal_length_px(90.0, 4)
    assert f == pytest.approx(2.0)
    np.testing.assert_allclose(pts[..., 2], -2.0)  # MuJoCo cameras look along -z
    # top-left pixel centre (row 0, col 0) is left (-x) and up (+y)
    np.testing.assert_allclose(pts[0, 0, :2], [(0.5 - 3) / f * 2.0, -(0.5 - 2) / f * 2.0])
    np.testing.assert_allclose(pts[..., 0], -pts[..., ::-1, 0])  # symmetric left/right


def test_camera_to_world_uses_pose_columns_as_axes():
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera x = world y
    out = camera_to_world(np.array([[1.0, 0.0, 0.0]]), np.array([1.0, 2.0, 3.0]), rot.reshape(-1))
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0]])


def test_depth_is_metric_and_points_land_on_the_floor_and_box(scene):
    model, data, camera = scene
    depth = camera.render_depth(data)
    assert depth.shape == (96, 128) and depth.dtype == np.float32
    seg = _segmentation(model, data, "cam", 128, 96)
    points, valid = depth_to_world_points(
        depth, camera.fovy, data.cam_xpos[camera.cam_id], data.cam_xmat[camera.cam_id], far=camera.far
    )
    all_points = np.full((valid.size, 3), np.nan)
    all_points[valid] = points
    floor = all_points[seg == model.geom("floor").id]
    assert len(floor) > 1000
    assert np.median(np.abs(floor[:, 2])) < 1e-3  # floor is z = 0
    assert np.percentile(np.abs(floor[:, 2]), 95) < 3e-3
    box = all_points[seg == model.geom("box").id]
    # every box point lies on the box surface: inside the box grown by 3 mm, and on one of its faces
    offset = np.abs(box - BOX_POS) - BOX_HALF
    assert np.all(offset < 3e-3)
    assert np.percentile(np.abs(offset.max(axis=1)), 90) < 3e-3


def test_points_of_a_known_sphere_lie_on_its_surface(scene):
    model, data, camera = scene
    seg = _segmentation(model, data, "cam", 128, 96)
    depth = camera.render_depth(data)
    points, valid = depth_to_world_points(
        depth, camera.fovy, data.cam_xpos[camera.cam_id], data.cam_xmat[camera.cam_id], far=camera.far
    )
    on_sphere = (seg == model.geom("sphere").id)[valid]
    radii = np.linalg.norm(points[on_sphere] - data.geom_xpos[model.geom("sphere").id], axis=1)
    assert on_sphere.sum() > 30
    # MuJoCo renders the sphere as a polygon mesh, so allow a few mm
    assert np.median(np.abs(radii - SPHERE_R)) < 2e-3
    assert np.max(np.abs(radii - SPHERE_R)) < 5e-3


def test_adroit_points_match_mujoco_ray_casts():
    """On the real Adroit scene and camera: each pixel's point is where MuJoCo's ray through it hits."""
    from lerobot_sodp.envs.adroit_config import AdroitEnvConfig

    env = AdroitEnvConfig(task="hammer").make_single_env()
    try:
        env.reset(seed=0)
        model, data, cam = env.sim.model, env.sim.data, env.camera
        depth = cam.render_depth(data)
        points, valid = depth_to_world_points(
            depth, cam.fovy, data.cam_xpos[cam.cam_id], data.cam_xmat[cam.cam_id], far=cam.far
        )
        height, width = depth.shape
        f = focal_length_px(cam.fovy, height)
        rot = data.cam_xmat[cam.cam_id].reshape(3, 3)
        origin = data.cam_xpos[cam.cam_id].copy()
        geom_id = np.zeros(1, dtype=np.int32)
        errors = []
        for k, pixel in enumerate(np.flatnonzero(valid)[::13]):
            row, col = divmod(pixel, width)
            ray = rot @ np.array([(col + 0.5 - width / 2) / f, -(row + 0.5 - height / 2) / f, -1.0])
            ray /= np.linalg.norm(ray)
            group = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # the groups the renderer draws
            dist = mujoco.mj_ray(model, data, origin, ray, group, 1, -1, geom_id)
            if dist > 0:
                errors.append(np.linalg.norm(origin + dist * ray - points[k * 13]))
    finally:
        env.close()
    errors = np.asarray(errors)
    assert len(errors) > 200
    assert np.median(errors) < 0.5e-3  # metres
    assert np.percentile(errors, 90) < 3e-3  # silhouette pixels may hit a neighbouring surface


def test_crop_removes_everything_outside_the_box():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(5000, 3))
    low, high = np.array([-0.5, -0.2, 0.0]), np.array([0.5, 0.3, 0.8])
    keep = crop_mask(pts, low, high)
    inside = np.all((pts >= low) & (pts <= high), axis=1)
    np.testing.assert_array_equal(keep, inside)
    assert 0 < keep.sum() < len(pts)
    assert crop_mask(pts, None, None).all()


def test_adroit_crop_drops_table_and_floor():
    from lerobot_sodp.envs.adroit_config import AdroitEnvConfig

    cfg = AdroitEnvConfig(task="pen")
    env = cfg.make_single_env()
    try:
        env.reset(seed=1)
        cam = env.camera
        cropped = cam.world_points(env.sim.data)
        cam.crop_low = cam.crop_high = None
        everything = cam.world_points(env.sim.data)
    finally:
        env.close()
    low, high = cfg.crop_box("pen")
    assert np.all(cropped >= np.array(low)) and np.all(cropped <= np.array(high))
    assert (everything[:, 2] < 0.001).sum() > 1000  # the table top (z = 0) and the floor fill the image
    assert len(cropped) < len(everything) / 2


def test_farthest_point_sampling_returns_distinct_spread_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, size=(4000, 3))
    out = farthest_point_sample(pts, 256)
    assert out.shape == (256, 3)
    assert len(np.unique(out, axis=0)) == 256
    # every sample is an input point
    d_in = np.linalg.norm(out[:, None] - pts[None], axis=-1).min(axis=1)
    assert d_in.max() < 1e-9

    def coverage(sample):  # farthest distance from an input point to its nearest sample
        return np.linalg.norm(pts[:, None] - sample[None], axis=-1).min(axis=1).max()

    assert coverage(out) < 0.75 * coverage(pts[:256])  # far better spread than the first 256 points
    np.testing.assert_array_equal(out, farthest_point_sample(pts, 256))  # deterministic
    np.testing.assert_array_equal(out[0], pts[0])  # starts at start_index
    np.testing.assert_array_equal(farthest_point_sample(pts, 256, start_index=7)[0], pts[7])


def test_farthest_point_sampling_keeps_rgb_with_its_point_and_pads():
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 1, size=(1000, 3))
    pts = np.concatenate([xyz, xyz[:, ::-1] * 0.5], axis=1)  # colour is a function of position
    out = farthest_point_sample(pts, 100)
    np.testing.assert_allclose(out[:, 3:], out[:, 2::-1] * 0.5)
    few = pts[:10]
    padded = farthest_point_sample(few, 64)
    assert padded.shape == (64, 6)
    np.testing.assert_array_equal(padded[:10], few)
    np.testing.assert_array_equal(padded[10:20], few)
    assert np.all(farthest_point_sample(pts[:0], 8) == 0)
    with pytest.raises(ValueError, match="D >= 3"):
        farthest_point_sample(np.zeros((5, 2)), 4)
