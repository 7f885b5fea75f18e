"""Pictures of keypoints: one episode's top-down view, a keypoint grid, and episode clips.

:func:`render_episode` replays one episode from its seed with every body's visual shapes, draws
on a wide top-down image the observed tool cloud, its grasp point, function point and effect
direction, the task's target and receiver points, and the tool cloud moved to the final pose the
keypoints imply; optionally it records a GIF (or MP4) of the episode from an oblique camera.
:func:`replay_record` does the same for episode ``i`` of a results JSON of ``keto evaluate
--json`` and compares the replayed outcome with the stored record.

:func:`keypoint_grid` is the paper's keypoint figure: tools in rows, tasks in columns, each cell
a tight top-down crop of the tool with the keypoints the policy predicts for that task. Row ``i``
is episode ``i`` of ``keto evaluate --seed S --tools T`` (env seed ``S + i``, tool ``i mod
len(T)``); the world is built once per row (with the fixed layout, the tool's settled pose and
its observed cloud do not depend on the task), so the three cells of a row show the same tool in
the same pose and differ only in their keypoints. A JSON next to the PNG holds every cell's
keypoints in the world frame and where they were drawn.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from keto import __version__
from keto.errors import KetoError
from keto.evaluation import EvalConfig, policy_rng
from keto.keypoints import Keypoints, rotation_2d
from keto.sim.camera import Camera, CameraConfig
from keto.sim.pybullet import p

#: a top-down view wide enough for the spawn region and every task's targets
OVERVIEW = CameraConfig(target=(0.52, -0.08, 0.0), height=1.3, width=480, height_px=480, fov=40.0, near=0.5,
                        far=2.0)
#: an oblique view for clips: the whole arm, the tool's spawn region and the task objects
CLIP_SIZE = (320, 240)
CLIP_EYE, CLIP_TARGET, CLIP_FOV = (1.45, -0.6, 1.35), (0.4, -0.04, 0.2), 50.0
#: a clip frame every this many physics steps (240 Hz until the tool acts), played at CLIP_FPS
CLIP_EVERY, CLIP_FPS = 8, 15

#: how keypoints are drawn, in every picture
GRASP_COLOUR = "#2ee62e"
FUNCTION_COLOUR = "#ff8c00"
EFFECT_COLOUR = "#ff8c00"
TARGET_COLOUR = "red"

#: keypoint grid geometry, in PNG pixels (the figure is saved at GRID_DPI, without a tight box,
#: so these are exact)
GRID_DPI = 100
GRID_CELL = 240
GRID_GAP = 8
GRID_LEFT, GRID_RIGHT, GRID_TOP, GRID_BOTTOM = 34, 8, 56, 44
#: the crop around a tool: this much margin (m) around the cloud and keypoints, at least this wide
GRID_MARGIN, GRID_MIN_SPAN = 0.02, 0.12
GRID_KIND = "keto-keypoint-grid"


def keypoint_policies() -> tuple[str, ...]:
    """The methods whose policies have keypoints to draw (from the method registry)."""
    from keto.methods import methods

    return tuple(m.name for m in methods() if m.keypoints)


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

    def __init__(self, env, every: int | None = None) -> None:
        self.env, self.every, self.count, self.frames = env, every or CLIP_EVERY, 0, []
        w, h = CLIP_SIZE
        self.view = p.computeViewMatrix(list(CLIP_EYE), list(CLIP_TARGET), [0, 0, 1])
        self.projection = p.computeProjectionMatrixFOV(CLIP_FOV, w / h, 0.1, 4.0)

    def __call__(self) -> None:
        if self.count % self.every == 0:
            self.grab()
        self.count += 1

    def grab(self) -> None:
        w, h = CLIP_SIZE
        _, _, rgb, _, _ = p.getCameraImage(w, h, self.view, self.projection, renderer=p.ER_TINY_RENDERER,
                                           physicsClientId=self.env.sim.client)
        self.frames.append(np.asarray(rgb, dtype=np.uint8).reshape(h, w, 4)[..., :3])


# ------------------------------------------------------------------------------------- one episode

def render_episode(task: str, policy: str, tools: str, seed: int, out: Path, video: Path | None = None,
                   tool_index: int | None = None, *, layout: str = "fixed", checkpoint: str | None = None,
                   explore: float = 0.0) -> dict[str, Any]:
    """Replay one episode and write the keypoint picture (and a clip). Returns the outcome, with
    the episode's ``tool`` name added.

    The episode runs exactly as :meth:`keto.evaluation.Runner.episode` runs it (same env seed,
    policy generator, keypoints -> action path, and an exception in the policy or the motion
    recorded as ``failure="error"``), only with visual shapes and cameras.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from keto.env import KetoEnv
    from keto.methods import make_policy
    from keto.policies import KeypointPolicy

    if video is not None:
        check_clip_path(Path(video))
    env = KetoEnv(task, tools, layout=layout, visual=True)
    try:
        pol = make_policy(policy, task, checkpoint, explore)
        if pol.privileged and not all(t.labelled for t in env.tools):
            unlabelled = next(t.name for t in env.tools if not t.labelled)
            raise KetoError(f"the {policy} policy needs tools with labelled parts; {unlabelled!r} has none")
        options = {} if tool_index is None else {"tool_index": tool_index}
        obs, info = env.reset(seed=seed, options=options)
        camera = Camera(env.sim, OVERVIEW)
        rgb = camera.render()[0]
        keypoints, action, outcome = None, None, None
        recorder = None
        try:
            privileged = env.privileged() if pol.privileged else None
            rng = policy_rng(seed)
            if isinstance(pol, KeypointPolicy):
                keypoints = pol.keypoints(obs, rng, privileged)
                action = pol.action_for(keypoints, obs, rng)
            else:
                action = pol.act(obs, rng, privileged)
            if video is not None:
                recorder = _Recorder(env)
                recorder.grab()  # the scene as observed, before the hand moves
                env.sim.step_callbacks.append(recorder)
            _, _, _, _, outcome = env.step(action)
        except KetoError:
            raise
        except Exception as err:  # as in Runner.episode: a mishap is the episode's outcome
            outcome = {"success": False, "grasped": False, "failure": "error",
                       "detail": f"{type(err).__name__}: {err}"}
        outcome = {**outcome, "tool": info["tool"]}

        project = Projector(camera)
        fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
        ax.imshow(rgb)
        cloud = obs["points"].astype(np.float64)
        uv = project(cloud)
        ax.scatter(uv[:, 0], uv[:, 1], s=1, c="#444444", alpha=0.5, label="observed cloud")
        target, receiver = obs["target"].astype(np.float64), obs["receiver"].astype(np.float64)
        t_uv, r_uv = project(target)[0], project(receiver)[0]
        ax.scatter(*t_uv, marker="x", s=80, c=TARGET_COLOUR, label="target point")
        ax.annotate("", xy=r_uv, xytext=t_uv, arrowprops={"arrowstyle": "->", "color": TARGET_COLOUR, "lw": 2})
        if keypoints is not None:
            g_uv, f_uv, e_uv = project(keypoints.as_array())
            ax.scatter(*g_uv, marker="o", s=70, facecolors="none", edgecolors=GRASP_COLOUR, linewidths=2,
                       label="grasp point")
            ax.scatter(*f_uv, marker="*", s=120, c=FUNCTION_COLOUR, label="function point")
            ax.annotate("", xy=e_uv, xytext=f_uv, arrowprops={"arrowstyle": "->", "color": EFFECT_COLOUR, "lw": 2})
        action = np.asarray(action, dtype=np.float64) if action is not None else None
        if action is not None and action.shape == (7,) and np.all(np.isfinite(action)):
            # the cloud moved rigidly to the final pose the action asks for
            turn = float(action[6] - action[3])
            moved = (rotation_2d(turn) @ (cloud[:, :2] - action[:2]).T).T + action[4:6]
            m_uv = project(np.column_stack([moved, cloud[:, 2]]))
            ax.scatter(m_uv[:, 0], m_uv[:, 1], s=1, c="#1f77b4", alpha=0.35, label="tool at final pose")
        ax.set_axis_off()
        ax.legend(loc="lower left", fontsize=7, markerscale=2, framealpha=0.8)
        status = "success" if outcome["success"] else f"failure: {outcome['failure']}"
        ax.set_title(f"{task} / {policy} / {info['tool']} / seed {seed}: {status}", fontsize=9)
        fig.tight_layout()
        # the clip first: it is the likelier to fail, and then neither file is written
        if recorder is not None and recorder.frames:
            write_clip(recorder.frames, video)
        _save_figure(fig, Path(out))
        plt.close(fig)
    finally:
        env.close()
    return outcome


# ------------------------------------------------------------------------ an episode of a results JSON

def load_results(path: Path) -> dict[str, Any]:
    """A results JSON of ``keto evaluate --json``: its config (validated) and records."""
    path = Path(path)
    if not path.exists():
        raise KetoError(f"--from {path}: no such file")
    if path.is_dir():
        raise KetoError(f"--from {path} is a folder, expected a results JSON of keto evaluate --json")
    try:
        result = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise KetoError(f"--from {path}: cannot read it ({type(err).__name__})") from None
    except json.JSONDecodeError as err:
        raise KetoError(f"--from {path} is not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from None
    if not isinstance(result, dict) or not isinstance(result.get("config"), dict) \
            or not isinstance(result.get("records"), list):
        raise KetoError(f"--from {path} is not a results JSON of keto evaluate --json (no config and records)")
    fields = set(EvalConfig.__dataclass_fields__)
    unknown = sorted(set(result["config"]) - fields)
    if unknown:
        raise KetoError(f"--from {path}: unknown config field {unknown[0]!r} (written by another keto version?)")
    try:
        config = EvalConfig(**result["config"])
        config.validate()
    except TypeError as err:
        raise KetoError(f"--from {path}: bad config ({err})") from None
    return {**result, "config": config}


def episode_record(results: dict[str, Any], index: int, path: Path | str = "results") -> dict[str, Any]:
    """The record of episode ``index`` (an index into the run, as in ``record["episode"]``)."""
    records = results["records"]
    by_index = {r.get("episode", i): r for i, r in enumerate(records) if isinstance(r, dict)}
    if index not in by_index:
        known = sorted(k for k in by_index if isinstance(k, int))
        held = f"episodes {known[0]}-{known[-1]}" if known else "no episodes"
        raise KetoError(f"--episode {index} is out of range: {path} holds {held}")
    record = by_index[index]
    missing = [k for k in ("success", "failure") if k not in record]
    if missing:
        raise KetoError(f"--from {path}: the record of episode {index} has no {missing[0]!r}")
    return record


def outcome_differences(outcome: dict[str, Any], record: dict[str, Any]) -> list[str]:
    """Where a replayed outcome differs from its record: tool, success, grasp, failure reason."""
    diffs = []
    for key in ("tool", "success", "grasped", "failure"):
        if key in record and key in outcome and outcome[key] != record[key]:
            diffs.append(f"{key} {outcome[key]!r} (recorded {record[key]!r})")
    return diffs


def replay_record(results: dict[str, Any], index: int, out: Path, video: Path | None = None
                  ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Replay episode ``index`` of ``results`` (from :func:`load_results`) with its task, policy,
    checkpoint, tools, layout and seed; write the picture (and clip). Returns (outcome, record)."""
    config: EvalConfig = results["config"]
    record = episode_record(results, index)
    from keto.env import resolve_tool_list

    count = len(resolve_tool_list(config.tools))
    outcome = render_episode(config.task, config.policy, config.tools, config.seed + index, out, video,
                             tool_index=index % count, layout=config.layout, checkpoint=config.checkpoint,
                             explore=config.explore)
    return outcome, record


# ----------------------------------------------------------------------------------- keypoint grid

def grid_size(rows: int, columns: int) -> tuple[int, int]:
    """(width, height) in pixels of a keypoint grid PNG."""
    width = GRID_LEFT + columns * GRID_CELL + (columns - 1) * GRID_GAP + GRID_RIGHT
    height = GRID_TOP + rows * GRID_CELL + (rows - 1) * GRID_GAP + GRID_BOTTOM
    return width, height


def cell_box(row: int, column: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1), PNG pixels, of a grid cell (x1, y1 exclusive)."""
    x0 = GRID_LEFT + column * (GRID_CELL + GRID_GAP)
    y0 = GRID_TOP + row * (GRID_CELL + GRID_GAP)
    return x0, y0, x0 + GRID_CELL, y0 + GRID_CELL


def predict_grid(tasks: list[str], policy: str, tools: str, count: int, seed: int = 0,
                 checkpoints: dict[str, str | None] | None = None, explore: float = 0.0,
                 image: bool = True) -> list[dict[str, Any]]:
    """The keypoints of every grid cell, without executing any episode.

    Row ``i`` builds one world (env seed ``seed + i``, tool ``i mod len(tools)``, fixed layout),
    observes the tool and asks each task's policy for its keypoints with the episode's policy
    generator, as episode ``i`` of ``keto evaluate`` does. With ``image`` each row also holds a
    top-down render of the tool, cropped around the cloud and every keypoint of the row.

    Returns one dict per row: ``seed``, ``tool``, ``tool_index``, ``cells`` (task -> keypoints),
    ``policy_version`` (task -> version), and with ``image`` ``rgb`` and ``camera``.
    """
    from keto.env import KetoEnv
    from keto.methods import get_method, make_policy
    from keto.policies import KeypointPolicy
    from keto.tasks import TASKS, make_task

    for task in tasks:
        if task not in TASKS:
            raise KetoError(f"unknown task {task!r} in --tasks (expected some of {', '.join(TASKS)})")
    if not get_method(policy).keypoints:  # before any world is built or model loaded
        raise KetoError(f"the {policy} policy predicts no keypoints to draw "
                        f"(keypoint policies: {', '.join(keypoint_policies())})")
    checkpoints = checkpoints or {}
    env = KetoEnv(tasks[0], tools, layout="fixed", visual=image)
    rows: list[dict[str, Any]] = []
    try:
        policies = {}
        for task in tasks:
            pol = make_policy(policy, task, checkpoints.get(task), explore)
            if not isinstance(pol, KeypointPolicy):
                raise KetoError(f"the {policy} policy predicts no keypoints to draw "
                                f"(keypoint policies: {', '.join(keypoint_policies())})")
            if pol.privileged and not all(t.labelled for t in env.tools):
                unlabelled = next(t.name for t in env.tools if not t.labelled)
                raise KetoError(f"the {policy} policy needs tools with labelled parts; {unlabelled!r} has none")
            policies[task] = pol
        for i in range(count):
            row_seed = seed + i
            obs, info = env.reset(seed=row_seed, options={"tool_index": i % len(env.tools)})
            if env.evaluate()["failure"] == "spawn_failed":
                raise KetoError(f"the tool {info['tool']} did not settle in view at seed {row_seed}; "
                                "try another --seed")
            cells = {}
            for task in tasks:
                pol = policies[task]
                scene = make_task(task, "fixed")  # its nominal frame: what the task's own world has
                target, receiver = scene.keypoints()
                task_obs = {"points": obs["points"], "target": target.astype(np.float32),
                            "receiver": receiver.astype(np.float32)}
                privileged = {**env.privileged(), "task": scene} if pol.privileged else None
                cells[task] = pol.keypoints(task_obs, policy_rng(row_seed), privileged)
            row: dict[str, Any] = {"seed": row_seed, "tool": info["tool"], "tool_index": info["tool_index"],
                                   "cells": cells, "policy_version": {t: policies[t].version for t in tasks}}
            if image:
                config = _crop_camera(obs["points"], [kp.as_array() for kp in cells.values()])
                camera = Camera(env.sim, config)
                row["rgb"], row["camera"] = camera.render()[0], camera
            rows.append(row)
    finally:
        env.close()
    return rows


def _crop_camera(points: np.ndarray, keypoints: list[np.ndarray], pixels: int = 2 * GRID_CELL) -> CameraConfig:
    """A top-down camera whose square view just holds the cloud and the keypoints."""
    xy = np.vstack([np.asarray(points, dtype=np.float64)[:, :2], *[k[:, :2] for k in keypoints]])
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    centre = (lo + hi) / 2
    span = max(float(np.max(hi - lo)) + 2 * GRID_MARGIN, GRID_MIN_SPAN)
    height = 1.0
    fov = float(np.rad2deg(2 * np.arctan(span / 2 / height)))
    return CameraConfig(target=(float(centre[0]), float(centre[1]), 0.0), height=height, width=pixels,
                        height_px=pixels, fov=fov, near=0.5, far=1.5)


def keypoint_grid(tasks: list[str], policy: str, tools: str, count: int, seed: int, out: Path,
                  checkpoints: dict[str, str | None] | None = None, explore: float = 0.0,
                  json_path: Path | None = None) -> dict[str, Any]:
    """Draw the keypoint grid (rows: tools, columns: tasks) to ``out`` and write its JSON to
    ``json_path`` (default: ``out`` with suffix ``.json``). Returns the JSON document."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    out = Path(out)
    json_path = Path(json_path) if json_path is not None else out.with_suffix(".json")
    check_grid_json_path(json_path)
    rows = predict_grid(tasks, policy, tools, count, seed, checkpoints, explore)
    width, height = grid_size(len(rows), len(tasks))
    fig = plt.figure(figsize=(width / GRID_DPI, height / GRID_DPI), dpi=GRID_DPI)
    fig.patch.set_facecolor("white")
    cells = []
    for r, row in enumerate(rows):
        project = Projector(row["camera"])
        for c, task in enumerate(tasks):
            x0, y0, x1, y1 = cell_box(r, c)
            ax = fig.add_axes([x0 / width, 1 - y1 / height, GRID_CELL / width, GRID_CELL / height])
            ax.imshow(row["rgb"], interpolation="antialiased", aspect="auto")
            ax.set_xticks([])
            ax.set_yticks([])
            kp: Keypoints = row["cells"][task]
            g_uv, f_uv, e_uv = project(kp.as_array())
            ax.annotate("", xy=e_uv, xytext=f_uv, zorder=3,
                        arrowprops={"arrowstyle": "-|>", "color": EFFECT_COLOUR, "lw": 2.5, "mutation_scale": 16,
                                    "shrinkA": 0, "shrinkB": 0})
            ax.scatter(*g_uv, marker="o", s=110, c=GRASP_COLOUR, edgecolors="black", linewidths=1, zorder=4)
            ax.scatter(*f_uv, marker="*", s=260, c=FUNCTION_COLOUR, edgecolors="black", linewidths=0.8, zorder=5)
            ax.set_xlim(-0.5, row["rgb"].shape[1] - 0.5)
            ax.set_ylim(row["rgb"].shape[0] - 0.5, -0.5)
            if r == 0:
                ax.set_title(task, fontsize=12, pad=4)
            if c == 0:
                ax.set_ylabel(f"{row['tool']}  (seed {row['seed']})", fontsize=8)
            to_png = lambda uv, ax=ax: [float(v) for v in _display_to_png(ax, uv, height)]  # noqa: E731
            effect = kp.effect[:2] - kp.function[:2]
            cells.append({
                "row": r, "column": c, "task": task, "tool": row["tool"], "tool_index": row["tool_index"],
                "seed": row["seed"],
                "grasp": [float(v) for v in kp.grasp], "grasp_yaw": float(kp.grasp_yaw),
                "function": [float(v) for v in kp.function], "effect": [float(v) for v in kp.effect],
                "effect_direction": [float(v) for v in effect / max(float(np.linalg.norm(effect)), 1e-12)],
                "pixels": {"box": [x0, y0, x1, y1], "grasp": to_png(g_uv), "function": to_png(f_uv),
                           "effect": to_png(e_uv)},
            })
    handles = [Line2D([], [], marker="o", ls="none", markersize=9, markerfacecolor=GRASP_COLOUR,
                      markeredgecolor="black", label="grasp point"),
               Line2D([], [], marker="*", ls="none", markersize=14, markerfacecolor=FUNCTION_COLOUR,
                      markeredgecolor="black", label="function point"),
               Line2D([], [], marker=r"$\rightarrow$", ls="none", markersize=16, color=EFFECT_COLOUR,
                      label="effect direction")]
    fig.legend(handles=handles, loc="lower center", ncol=3, frameon=False, fontsize=10,
               bbox_to_anchor=(0.5, 0.0))
    fig.suptitle(f"{policy} keypoints: {tools}, seed {seed} + row", fontsize=11, y=1 - 8 / height, va="top")
    doc = {
        "kind": GRID_KIND, "keto_version": __version__,
        "policy": policy, "tools": tools, "seed": seed, "count": count, "tasks": list(tasks),
        "layout": "fixed", "explore": explore,
        "checkpoints": {t: (None if not checkpoints or checkpoints.get(t) is None else str(checkpoints[t]))
                        for t in tasks},
        "policy_versions": rows[0]["policy_version"] if rows else {},
        "note": "row i: env seed seed+i, tool i mod len(tools), as episode i of keto evaluate; keypoints in the "
                "world frame (m) before grasp selection; pixels: where they are drawn in the PNG",
        "image": {"file": out.name, "width": width, "height": height, "rows": len(rows), "columns": len(tasks)},
        "rows": [{"tool": row["tool"], "tool_index": row["tool_index"], "seed": row["seed"],
                  "crop": {"centre": [float(v) for v in row["camera"].config.target[:2]],
                           "span": float(2 * row["camera"].config.height
                                         * np.tan(np.deg2rad(row["camera"].config.fov) / 2))}}
                 for row in rows],
        "cells": cells,
    }
    _save_figure(fig, out)
    plt.close(fig)
    _write_text(json_path, json.dumps(doc, indent=2) + "\n")
    return doc


def _display_to_png(ax, uv: np.ndarray, height: int) -> np.ndarray:
    x, y = ax.transData.transform(np.asarray(uv, dtype=np.float64))
    return np.array([x, height - y])


def check_grid_json_path(path: Path) -> None:
    """The grid's JSON may replace an earlier grid JSON, never another file."""
    path = Path(path)
    if path.is_dir():
        raise KetoError(f"{path} is a folder; the grid's JSON goes there")
    if path.exists():
        try:
            kind = json.loads(path.read_text()).get("kind")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
            kind = None
        if kind != GRID_KIND:
            raise KetoError(f"{path} exists and is not a keypoint grid JSON; choose another --out")


# -------------------------------------------------------------------------------------------- files

def check_clip_path(path: Path) -> None:
    """A GIF, or an MP4 when imageio can write one: a one-line error before any work otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix == ".gif":
        return
    if suffix == ".mp4":
        import importlib.util

        if importlib.util.find_spec("imageio_ffmpeg") is None:
            raise KetoError(f"--video {path}: MP4 needs the imageio-ffmpeg package, which is not installed "
                            "(pip install imageio-ffmpeg); or use a .gif")
        return
    raise KetoError(f"--video {path} must be a .gif or .mp4 file")


def write_clip(frames: list[np.ndarray], path: Path, fps: int = CLIP_FPS) -> None:
    """GIF or MP4 by the file's suffix, written atomically."""
    import imageio.v3 as iio

    path = Path(path)
    check_clip_path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        if path.suffix.lower() == ".gif":
            iio.imwrite(tmp, np.stack(frames), duration=1000 / fps, loop=0)
        else:
            try:
                iio.imwrite(tmp, np.stack(frames), fps=fps, codec="libx264", plugin="FFMPEG",
                            macro_block_size=8)
            except Exception as err:  # imageio needs its ffmpeg plugin for MP4
                raise KetoError(f"cannot write {path}: MP4 needs imageio-ffmpeg ({type(err).__name__}: {err}); "
                                "use .gif") from None
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _save_figure(fig, path: Path) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_text(path: Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


__all__ = ["CLIP_SIZE", "OVERVIEW", "Projector", "cell_box", "check_clip_path", "episode_record",
           "grid_size", "keypoint_grid", "load_results", "outcome_differences", "predict_grid", "render_episode",
           "replay_record", "write_clip"]
