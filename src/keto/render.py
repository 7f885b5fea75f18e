"""Pictures of an episode: the top-down view with the keypoints drawn, and episode clips.

:func:`render_episode` replays one episode from its seed with every body's visual shapes, draws
on a wide top-down image the observed tool cloud, its grasp point, function point and effect
direction, the task's target and receiver points, and the tool cloud moved to the final pose the
keypoints imply; optionally it records a GIF (or MP4) of the episode from an oblique camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from keto.errors import KetoError
from keto.evaluation import policy_rng
from keto.keypoints import rotation_2d
from keto.sim.camera import Camera, CameraConfig
from keto.sim.pybullet import p

#: a top-down view wide enough for the spawn region and every task's targets
OVERVIEW = CameraConfig(target=(0.52, -0.08, 0.0), height=1.3, width=480, height_px=480, fov=40.0, near=0.5,
                        far=2.0)
#: an oblique view for clips
CLIP_SIZE = (320, 240)


@dataclass
class Projector:
    """World points to pixel coordinates of a camera."""

    camera: Camera

    def __call__(self, points: np.ndarray) -> np.ndarray:
        c = self.camera.config
        vp = np.array(self.camera.projection).reshape(4, 4).T @ np.array(self.camera.view).reshape(4, 4).T
        pts = np.atleast_2d(points)
        clip = vp @ np.vstack([pts.T, np.ones(len(pts))])
        ndc = clip[:3] / clip[3]
        u = (ndc[0] + 1) / 2 * c.width - 0.5
        v = (1 - ndc[1]) / 2 * c.height_px - 0.5
        return np.stack([u, v], axis=1)


class _Recorder:
    """Grabs a frame every ``every`` physics steps from an oblique camera."""

    def __init__(self, env, every: int = 8) -> None:
        self.env, self.every, self.count, self.frames = env, every, 0, []
        w, h = CLIP_SIZE
        self.view = p.computeViewMatrix([1.25, -0.75, 0.75], [0.5, -0.05, 0.02], [0, 0, 1])
        self.projection = p.computeProjectionMatrixFOV(50, w / h, 0.1, 4.0)

    def __call__(self) -> None:
        if self.count % self.every == 0:
            w, h = CLIP_SIZE
            _, _, rgb, _, _ = p.getCameraImage(w, h, self.view, self.projection, renderer=p.ER_TINY_RENDERER,
                                               physicsClientId=self.env.sim.client)
            self.frames.append(np.asarray(rgb, dtype=np.uint8).reshape(h, w, 4)[..., :3])
        self.count += 1


def render_episode(task: str, policy: str, tools: str, seed: int, out: Path, video: Path | None = None,
                   tool_index: int | None = None) -> dict[str, Any]:
    """Replay one episode and write the keypoint picture (and a clip). Returns the outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from keto.env import KetoEnv
    from keto.policies import KeypointPolicy, make_policy

    env = KetoEnv(task, tools, visual=True)
    pol = make_policy(policy, task)
    options = {} if tool_index is None else {"tool_index": tool_index}
    obs, info = env.reset(seed=seed, options=options)
    privileged = env.privileged() if pol.privileged else None
    rng = policy_rng(seed)
    keypoints = None
    if isinstance(pol, KeypointPolicy):
        keypoints = pol.keypoints(obs, rng, privileged)
        action = pol.action_for(keypoints, obs, rng)
    else:
        action = pol.act(obs, rng, privileged)

    camera = Camera(env.sim, OVERVIEW)
    rgb = camera.render()[0]
    project = Projector(camera)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.imshow(rgb)
    cloud = obs["points"].astype(np.float64)
    uv = project(cloud)
    ax.scatter(uv[:, 0], uv[:, 1], s=1, c="#444444", alpha=0.5, label="observed cloud")
    target, receiver = obs["target"].astype(np.float64), obs["receiver"].astype(np.float64)
    t_uv, r_uv = project(target)[0], project(receiver)[0]
    ax.scatter(*t_uv, marker="x", s=80, c="red", label="target point")
    ax.annotate("", xy=r_uv, xytext=t_uv, arrowprops={"arrowstyle": "->", "color": "red", "lw": 2})
    if keypoints is not None:
        g_uv, f_uv, e_uv = project(keypoints.as_array())
        ax.scatter(*g_uv, marker="o", s=70, facecolors="none", edgecolors="lime", linewidths=2, label="grasp point")
        ax.scatter(*f_uv, marker="*", s=120, c="orange", label="function point")
        ax.annotate("", xy=e_uv, xytext=f_uv, arrowprops={"arrowstyle": "->", "color": "orange", "lw": 2})
    # the cloud moved rigidly to the final pose the action asks for
    turn = float(action[6] - action[3])
    moved = (rotation_2d(turn) @ (cloud[:, :2] - action[:2]).T).T + action[4:6]
    m_uv = project(np.column_stack([moved, cloud[:, 2]]))
    ax.scatter(m_uv[:, 0], m_uv[:, 1], s=1, c="#1f77b4", alpha=0.35, label="tool at final pose")
    ax.set_axis_off()
    ax.legend(loc="lower left", fontsize=7, markerscale=2, framealpha=0.8)

    recorder = None
    if video is not None:
        recorder = _Recorder(env)
        env.sim.step_callbacks.append(recorder)
    _, _, _, _, outcome = env.step(action)
    status = "success" if outcome["success"] else f"failure: {outcome['failure']}"
    ax.set_title(f"{task} / {policy} / {info['tool']} / seed {seed}: {status}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    if recorder is not None and recorder.frames:
        write_clip(recorder.frames, video)
    env.close()
    return outcome


def write_clip(frames: list[np.ndarray], path: Path, fps: int = 15) -> None:
    """GIF or MP4 by the file's suffix."""
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000 / fps, loop=0)
    elif path.suffix.lower() == ".mp4":
        try:
            iio.imwrite(path, np.stack(frames), fps=fps, codec="libx264")
        except Exception as err:  # imageio needs its ffmpeg plugin for MP4
            raise KetoError(f"cannot write {path}: MP4 needs imageio-ffmpeg ({type(err).__name__}); use .gif") from None
    else:
        raise KetoError(f"unknown video format {path.suffix!r} (expected .gif or .mp4)")
