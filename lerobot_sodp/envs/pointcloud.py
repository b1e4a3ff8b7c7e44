"""Depth image -> DP3-style point cloud: back-project into the world frame, crop, farthest-point sample.

The functions are pure (numpy in, numpy out) so the geometry can be tested on its own; `DepthPointCloudCamera`
holds the one MuJoCo renderer an env needs. MuJoCo's `Renderer` with depth enabled already returns *metric*
depth (distance along the camera's viewing axis, in metres: it undoes the OpenGL projection with the model's
znear/zfar), so no further buffer conversion is needed here; background pixels read as the far plane.
MuJoCo cameras look along their local -z axis with +y up and +x to the right, and `fovy` is the vertical
field of view in degrees.
"""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

# Pixels at or beyond this fraction of the far plane are background (nothing was drawn there).
_FAR_FRACTION = 0.99


def focal_length_px(fovy_deg: float, height: int) -> float:
    """Focal length in pixels of a pinhole camera of vertical field of view `fovy_deg` and `height` rows."""
    return 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)


def pixel_rays(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """(H*W, 3) camera-frame ray of each pixel centre, scaled to z = -1: a pixel's point is ray * depth.

    Row 0 is the top of the image (as `mujoco.Renderer` returns it); pixel centres sit at +0.5.
    """
    f = focal_length_px(fovy_deg, height)
    cols = (np.arange(width, dtype=np.float64) + 0.5 - width / 2.0) / f
    rows = (np.arange(height, dtype=np.float64) + 0.5 - height / 2.0) / f
    x = np.broadcast_to(cols[None, :], (height, width))
    y = np.broadcast_to(-rows[:, None], (height, width))
    return np.stack([x, y, -np.ones((height, width))], axis=-1).reshape(-1, 3)


def depth_to_camera_points(depth: np.ndarray, fovy_deg: float) -> np.ndarray:
    """(H, W) metric depth -> (H*W, 3) points in the camera frame (x right, y up, looking along -z)."""
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got shape {depth.shape}")
    return pixel_rays(*depth.shape, fovy_deg) * depth.reshape(-1, 1).astype(np.float64)


def camera_to_world(points_cam: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray) -> np.ndarray:
    """Camera-frame points -> world frame, given MuJoCo's `data.cam_xpos` (3,) and `data.cam_xmat` (9,)."""
    rot = np.asarray(cam_mat, dtype=np.float64).reshape(3, 3)
    return points_cam @ rot.T + np.asarray(cam_pos, dtype=np.float64)


def depth_to_world_points(
    depth: np.ndarray,
    fovy_deg: float,
    cam_pos: np.ndarray,
    cam_mat: np.ndarray,
    far: float | None = None,
    rays: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a metric depth image into world-frame points.

    Returns (points (M, 3), valid (H*W,) bool): `valid` marks the pixels kept (those nearer than the far plane
    when `far` is given), so per-pixel data such as RGB can be selected the same way. `rays` may pass
    `pixel_rays(H, W, fovy_deg)` computed once.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got shape {depth.shape}")
    flat = depth.reshape(-1)
    valid = np.isfinite(flat)
    if far is not None:
        valid &= flat < _FAR_FRACTION * far
    if rays is None:
        rays = pixel_rays(*depth.shape, fovy_deg)
    points_cam = rays[valid] * flat[valid, None].astype(np.float64)
    return camera_to_world(points_cam, cam_pos, cam_mat), valid


def crop_mask(points: np.ndarray, low: np.ndarray | None, high: np.ndarray | None) -> np.ndarray:
    """Boolean mask of the points inside the axis-aligned box [low, high] (either bound may be None)."""
    keep = np.ones(len(points), dtype=bool)
    if low is not None:
        keep &= np.all(points[:, :3] >= np.asarray(low, dtype=np.float64), axis=1)
    if high is not None:
        keep &= np.all(points[:, :3] <= np.asarray(high, dtype=np.float64), axis=1)
    return keep


def farthest_point_sample(points: np.ndarray, n_points: int, start_index: int = 0) -> np.ndarray:
    """`n_points` rows of `points` (M, D), D >= 3, chosen by farthest-point sampling on xyz (open3d).

    Deterministic: open3d starts from `start_index` and is otherwise greedy. With fewer than `n_points` input
    points the cloud is padded by repeating its points in order; an empty input gives zeros (the env keeps
    running even when the crop leaves nothing, e.g. the hand blocks the camera).
    """
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (M, D) with D >= 3, got shape {points.shape}")
    m = len(points)
    if m == 0:
        return np.zeros((n_points, points.shape[1]), dtype=points.dtype)
    if m <= n_points:
        return points[np.resize(np.arange(m), n_points)]
    if not 0 <= start_index < m:
        raise ValueError(f"start_index must be in [0, {m}), got {start_index}")
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.ascontiguousarray(points[:, :3], np.float64))
    )
    extra = points.shape[1] - 3
    if extra:
        if extra != 3:
            raise ValueError(f"points may carry 3 extra channels (RGB), got {extra}")
        cloud.colors = o3d.utility.Vector3dVector(np.ascontiguousarray(points[:, 3:], np.float64))
    sampled = cloud.farthest_point_down_sample(n_points, start_index)
    out = np.asarray(sampled.points)
    if extra:
        out = np.concatenate([out, np.asarray(sampled.colors)], axis=1)
    return out.astype(points.dtype, copy=False)


class DepthPointCloudCamera:
    """One MuJoCo camera rendered to depth (and RGB if `point_dim` is 6), made into an (N, point_dim) cloud.

    Points are float32 world-frame xyz (metres), then RGB in [0, 1] when `point_dim=6`. Shadows and
    reflections are off for the RGB pass: they cost most of the software-GL time and carry no geometry.
    """

    def __init__(
        self,
        model,
        camera: str,
        width: int = 84,
        height: int = 84,
        n_points: int = 512,
        point_dim: int = 3,
        crop_low: tuple[float, float, float] | None = None,
        crop_high: tuple[float, float, float] | None = None,
    ):
        import mujoco

        if point_dim not in (3, 6):
            raise ValueError(f"point_dim must be 3 (xyz) or 6 (xyz + rgb), got {point_dim}")
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"camera '{camera}' is not in the model; it has {names}")
        if np.any(model.cam_sensorsize[cam_id] > 0):
            raise ValueError(
                f"camera '{camera}' uses sensor-size intrinsics; only fovy cameras are supported"
            )
        self.model = model
        self.camera = camera
        self.cam_id = cam_id
        self.fovy = float(model.cam_fovy[cam_id])
        self.n_points = n_points
        self.point_dim = point_dim
        self.crop_low = None if crop_low is None else np.asarray(crop_low, dtype=np.float64)
        self.crop_high = None if crop_high is None else np.asarray(crop_high, dtype=np.float64)
        self.far = float(model.vis.map.zfar * model.stat.extent)
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        self._rays = pixel_rays(height, width, self.fovy)
        self._mujoco = mujoco

    def render_depth(self, data) -> np.ndarray:
        """(H, W) float32 metric depth from this camera."""
        self._renderer.enable_depth_rendering()
        self._renderer.update_scene(data, camera=self.camera)
        return self._renderer.render()

    def render_rgb(self, data) -> np.ndarray:
        """(H, W, 3) uint8 colour image from this camera, without shadows or reflections."""
        self._renderer.disable_depth_rendering()
        self._renderer.update_scene(data, camera=self.camera)
        flags = self._renderer.scene.flags
        flags[self._mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[self._mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return self._renderer.render()

    def world_points(self, data) -> np.ndarray:
        """All cropped world-frame points (M, point_dim) of the current frame, before sampling."""
        depth = self.render_depth(data)
        points, valid = depth_to_world_points(
            depth,
            self.fovy,
            data.cam_xpos[self.cam_id],
            data.cam_xmat[self.cam_id],
            far=self.far,
            rays=self._rays,
        )
        if self.point_dim == 6:
            rgb = self.render_rgb(data).reshape(-1, 3)[valid].astype(np.float64) / 255.0
            points = np.concatenate([points, rgb], axis=1)
        return points[crop_mask(points, self.crop_low, self.crop_high)]

    def __call__(self, data, rng: np.random.Generator | None = None) -> np.ndarray:
        """(n_points, point_dim) float32 cloud; FPS starts at index 0, or at a draw from `rng` when given."""
        points = self.world_points(data)
        start = int(rng.integers(len(points))) if rng is not None and len(points) > self.n_points else 0
        return farthest_point_sample(points, self.n_points, start).astype(np.float32)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
