"""A top-down depth camera with segmentation, and back-projection to a world-frame tool cloud.

The camera looks straight down from ``height`` above the table at the tool's spawn region, its
image up axis along world +x. It renders with PyBullet's TinyRenderer (CPU, no GL context).
Intrinsics of the default camera (256 x 256, 30 degree field of view):
fx = fy = 128 / tan(15 deg) = 477.7 px, cx = cy = 128 px; at 1.0 m a pixel covers 2.1 mm, so a
20 cm x 2 cm handle alone covers about 900 pixels and a whole tool 1000-3000.

Only the tool's pixels (by the segmentation mask) become points, so the table and the task
objects never enter the observation; the robot is parked out of view at capture time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from keto.sim.pybullet import Sim, p

NUM_POINTS = 1024


@dataclass(frozen=True)
class CameraConfig:
    """Pose and intrinsics of the top-down camera.

    Args:
        target: the point on the table the camera looks at (world, m).
        height: camera height above ``target``.
        width, height_px: image size in pixels.
        fov: vertical field of view in degrees.
        near, far: clip planes in metres.
        depth_noise: standard deviation (m) of Gaussian noise along each pixel's ray; 0 = off.
    """

    target: tuple[float, float, float] = (0.45, -0.22, 0.0)
    height: float = 1.0
    width: int = 256
    height_px: int = 256
    fov: float = 30.0
    near: float = 0.5
    far: float = 1.5
    depth_noise: float = 0.0

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix K in pixels."""
        f = (self.height_px / 2) / np.tan(np.deg2rad(self.fov) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height_px / 2], [0, 0, 1.0]])

    @property
    def position(self) -> np.ndarray:
        return np.array(self.target) + np.array([0, 0, self.height])


class Camera:
    def __init__(self, sim: Sim, config: CameraConfig | None = None) -> None:
        self.sim = sim
        self.config = config or CameraConfig()
        c = self.config
        self.view = p.computeViewMatrix(c.position.tolist(), list(c.target), [1, 0, 0])
        self.projection = p.computeProjectionMatrixFOV(c.fov, c.width / c.height_px, c.near, c.far)
        vp = np.array(self.projection).reshape(4, 4).T @ np.array(self.view).reshape(4, 4).T
        self._inverse = np.linalg.inv(vp)
        u = (2 * (np.arange(c.width) + 0.5) / c.width) - 1
        v = 1 - (2 * (np.arange(c.height_px) + 0.5) / c.height_px)
        self._ndc_x, self._ndc_y = np.meshgrid(u, v)

    def render(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb uint8 HxWx3, OpenGL depth buffer HxW in [0, 1], segmentation HxW body ids)."""
        c = self.config
        with self.sim.timed("render"):
            _, _, rgb, depth, seg = p.getCameraImage(c.width, c.height_px, self.view, self.projection,
                                                     renderer=p.ER_TINY_RENDERER, physicsClientId=self.sim.client)
        rgb = np.asarray(rgb, dtype=np.uint8).reshape(c.height_px, c.width, 4)[..., :3]
        return rgb, np.asarray(depth, dtype=np.float32).reshape(c.height_px, c.width), \
            np.asarray(seg, dtype=np.int32).reshape(c.height_px, c.width)

    def backproject(self, depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """World-frame points of the masked pixels of a depth buffer."""
        z = 2.0 * depth[mask].astype(np.float64) - 1.0
        ndc = np.stack([self._ndc_x[mask], self._ndc_y[mask], z, np.ones_like(z)])
        world = self._inverse @ ndc
        return (world[:3] / world[3]).T

    def tool_cloud(self, body: int, rng: np.random.Generator, count: int = NUM_POINTS) -> tuple[np.ndarray, int]:
        """Exactly ``count`` world points on the tool body, and how many pixels it covered.

        Points are drawn from the tool's pixels without replacement (with replacement only if it
        covers fewer pixels than ``count``).
        """
        _, depth, seg = self.render()
        with self.sim.timed("cloud"):
            mask = seg == body
            points = self.backproject(depth, mask)
            pixels = len(points)
            if pixels == 0:
                return np.zeros((0, 3)), 0
            if self.config.depth_noise > 0:
                rays = points - self.config.position
                rays /= np.linalg.norm(rays, axis=1, keepdims=True)
                points = points + rays * rng.normal(0, self.config.depth_noise, (pixels, 1))
            index = rng.choice(pixels, size=count, replace=pixels < count)
        return points[index], pixels
