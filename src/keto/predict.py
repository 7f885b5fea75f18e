"""``keto predict``: the learned keypoints on a real capture (a depth image or a point cloud).

The pipeline is the simulator's observation rebuilt from real data (:mod:`keto.perception`):
read the input, fit and remove the table plane, segment the tool, express it in the table frame,
draw exactly 1024 points (what the simulated camera hands the policy), and let the task's
keypoint generator (256 CVAE proposals ranked by its evaluator, as :class:`~keto.policies.learned.KetoPolicy`
does) pick the grasp, function and effect points. The result is written as ``keypoints.json``
(keypoints in the table frame, in the input's frame and, for depth images, in pixels), an
``overlay.png`` and the segmented ``tool.ply``, all only once every step has succeeded, each to a
temporary file renamed into place.
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from keto import __version__
from keto import perception as P
from keto.errors import KetoError
from keto.models.checkpoint import CANDIDATES
from keto.sim.camera import NUM_POINTS

#: sizes of the simulated training tools (keto.tools.generator), for the scale note in the JSON
SIM_HANDLE_LENGTH = (0.20, 0.30)
SIM_HEAD_LENGTH = (0.06, 0.20)
SIM_THICKNESS = (0.02, 0.04)
#: the length of the simulated tools' clouds along their main axis (40 tools of each built-in set, measured)
SIM_CLOUD_LENGTH = (0.21, 0.39)
FILES = ("keypoints.json", "overlay.png", "tool.ply")
MAX_CLOUD_SPAN = 50.0  # m: a tabletop capture spanning more is in other units


@dataclass
class Options:
    """What ``keto predict`` was asked for (the CLI's flags)."""

    task: str
    checkpoint: Path | None = None
    intrinsics: P.Intrinsics | None = None  # None: Kinect v2 for depth images
    depth_scale: float | None = None  # None: 1.0 for .npy, 0.001 for .png
    rgb: Path | None = None
    seed: int = 0
    min_height: float = 0.005
    colour: bool = True  # recover parts the depth missed from the RGB image
    tool_only: bool = False  # the cloud is already the tool alone, in a table frame
    candidates: int | None = None  # None: the checkpoint's 256


@dataclass
class Capture:
    """The input as read: a point cloud (``depth`` None) or a back-projected depth image."""

    path: Path
    points: np.ndarray  # (N, 3) finite points in the input frame
    depth: np.ndarray | None = None  # (H, W) metres, NaN invalid
    pixels: np.ndarray | None = None  # (N, 2) (row, col) of each point, depth inputs only
    rgb: np.ndarray | None = None  # (H, W, 3) uint8
    intrinsics: P.Intrinsics | None = None
    depth_scale: float | None = None

    @property
    def kind(self) -> str:
        return "depth" if self.depth is not None else "cloud"


@dataclass
class Prediction:
    """Everything ``keto predict`` found; ``record`` is what keypoints.json holds."""

    capture: Capture
    record: dict[str, Any]
    tool_table: np.ndarray  # (M, 3) every tool point, table frame
    keypoints_table: np.ndarray  # (3, 3) grasp, function, effect
    tool_px: np.ndarray | None = None  # (H, W) bool from depth
    colour_px: np.ndarray | None = None  # (H, W) bool recovered from colour
    keypoints_px: np.ndarray | None = None  # (3, 2) (u, v)
    table_xy: np.ndarray | None = None  # (K, 2) a sample of table points, table frame (clouds)
    timings: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------ input

def validate(options: Options) -> None:
    """Fail early (before any file is read) on flags that cannot work."""
    from keto.tasks import TASKS

    if options.task not in TASKS:
        raise KetoError(f"unknown task {options.task!r} (expected one of {', '.join(TASKS)})")
    if not (np.isfinite(options.min_height) and 0 < options.min_height < 0.2):
        raise KetoError(f"--min-height must be in (0, 0.2) m, got {options.min_height}")
    if options.depth_scale is not None and not (np.isfinite(options.depth_scale) and options.depth_scale > 0):
        raise KetoError(f"--depth-scale must be a positive number, got {options.depth_scale}")


def read_capture(path: Path, options: Options) -> Capture:
    """Read a point cloud or a depth image (and its RGB), by extension and, for .npy, by shape."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.exists():
        raise KetoError(f"input {path} does not exist")
    if path.is_dir():
        raise KetoError(f"input {path} is a folder, expected a point cloud or a depth image")
    if suffix not in (".ply", ".pcd", ".npy", ".png"):
        raise KetoError(f"{path}: unknown input format {suffix or '(no extension)'!r} (expected a point cloud "
                        ".ply, .pcd, .npy (N x 3) or a depth image .npy (H x W), .png (16-bit)")
    array = P.load_npy(path) if suffix == ".npy" else None
    if suffix in (".ply", ".pcd") or (array is not None and P.is_cloud_array(array)):
        for flag, value in (("--intrinsics", options.intrinsics), ("--rgb", options.rgb),
                            ("--depth-scale", options.depth_scale)):
            if value is not None:
                raise KetoError(f"{flag} applies to depth images; {path} is a point cloud")
        if array is not None:
            points = P.cloud_from_array(array, path)
            if len(points) == 0:
                raise KetoError(f"{path} holds no points")
            finite = np.all(np.isfinite(points), axis=1)
            if not finite.any():
                raise KetoError(f"{path}: every point is NaN or infinite")
            points = points[finite]
        else:
            points = P.read_point_cloud(path)
        span = float(np.ptp(points, axis=0).max())
        if span > MAX_CLOUD_SPAN and not options.tool_only:
            raise KetoError(f"{path}: the cloud spans {span:.0f} units; keto expects metres "
                            "(a cloud in millimetres? divide it by 1000)")
        return Capture(path, points)
    if options.tool_only:
        raise KetoError(f"--tool-only applies to point clouds; {path} is a depth image")
    scale = options.depth_scale if options.depth_scale is not None else (1.0 if suffix == ".npy" else 0.001)
    depth = P.depth_from_array(array, path, scale) if array is not None else P.read_depth(path, scale)
    intrinsics = options.intrinsics or P.KINECT_V2
    rgb = P.read_rgb(options.rgb, depth.shape) if options.rgb is not None else None
    points, pixels = P.backproject(depth, intrinsics)
    return Capture(path, points, depth, pixels, rgb, intrinsics, scale)


# --------------------------------------------------------------------------------------- pipeline

def _generator(options: Options):
    from keto.checkpoints import default_checkpoint
    from keto.models.generator import KeypointGenerator

    folder = options.checkpoint if options.checkpoint is not None else default_checkpoint(options.task)
    return Path(folder), KeypointGenerator.load(folder, options.task)


def predict(path: Path, options: Options) -> Prediction:
    """Run the whole pipeline on one input; raises a one-line KetoError on any bad input."""
    start = time.perf_counter()
    validate(options)
    timings: dict[str, float] = {}
    capture = read_capture(path, options)
    timings["read"] = time.perf_counter() - start
    t = time.perf_counter()
    folder, model = _generator(options)
    timings["load_model"] = time.perf_counter() - t
    # one stream per use, so that (say) drawing the table for the picture never changes the model's input
    plane_rng, sample_rng, model_rng, picture_rng = (np.random.default_rng(s)
                                                     for s in np.random.SeedSequence(options.seed).spawn(4))

    t = time.perf_counter()
    record: dict[str, Any] = {"keto_version": __version__, "task": options.task, "checkpoint": str(folder),
                              "input": str(Path(path).resolve()), "input_kind": capture.kind, "seed": options.seed}
    tool_px = colour_px = table_xy = None
    if capture.kind == "cloud" and options.tool_only:
        # already the tool in a table frame: nothing to fit, nothing to move
        transform = np.eye(4)
        tool_input = capture.points
        record["plane"] = None
        counts = {"input": len(capture.points), "plane_inliers": None, "tool": len(tool_input)}
    else:
        border = None
        if capture.kind == "depth":
            h, w = capture.depth.shape
            r, c = capture.pixels[:, 0], capture.pixels[:, 1]
            pixels_in = np.minimum(np.minimum(r, h - 1 - r), np.minimum(c, w - 1 - c))
            border = pixels_in * capture.points[:, 2] / max(capture.intrinsics.fx, capture.intrinsics.fy)
        seg = P.segment_tool(capture.points, plane_rng, min_height=options.min_height, border=border,
                             viewpoint=np.zeros(3) if capture.kind == "depth" else None,
                             forward=np.array([0.0, -1.0, 0.0]) if capture.kind == "depth" else None)
        tool_input = capture.points[seg.tool]
        recovered = 0
        if capture.kind == "depth":
            tool_px = P.image_mask(capture.pixels[seg.tool], capture.depth.shape)
            if capture.rgb is not None and options.colour:
                table_px = P.image_mask(capture.pixels[seg.plane.inliers], capture.depth.shape)
                colour_px = P.recover_from_colour(capture.rgb, tool_px, table_px)
                extra = _recovered_points(capture, seg.plane, colour_px)
                recovered = len(extra)
                tool_input = np.concatenate([tool_input, extra])
        transform = P.table_transform(seg.table_from_input[:3, :3], seg.plane.offset, tool_input)
        if capture.kind == "cloud":
            inliers = capture.points[seg.plane.inliers]
            inliers = inliers[picture_rng.choice(len(inliers), size=min(20000, len(inliers)), replace=False)]
            table_xy = P.apply(transform, inliers)[:, :2]
        record["plane"] = {
            "coefficients": seg.plane.coefficients,
            "equation": "a*x + b*y + c*z + d = 0 in the input frame; (a, b, c) the unit normal, pointing up "
                        "(to the sensor); d the sensor's height above the table for depth images",
            "rms_m": seg.plane.rms, "inlier_fraction": float(seg.plane.inliers.mean()),
            "tilt_deg": _tilt(seg.plane.normal) if capture.kind == "depth" else None,
        }
        counts = {"input": len(capture.points), "plane_inliers": int(seg.plane.inliers.sum()),
                  "above_table": int(seg.candidates.sum()), "tool": len(tool_input),
                  "tool_from_depth": int(seg.tool.sum()), "tool_from_colour": recovered}
        record["surrounded_by_table"] = seg.surrounded
    timings["segment"] = time.perf_counter() - t

    if len(tool_input) < 10:
        raise KetoError(f"{path}: only {len(tool_input)} tool points; at least 10 are needed")
    tool_table = P.apply(transform, tool_input)
    cloud = P.resample(tool_table, NUM_POINTS, sample_rng)
    counts["model_input"] = NUM_POINTS
    t = time.perf_counter()
    candidates = options.candidates or CANDIDATES
    scored = model.propose(cloud, model_rng, candidates)
    timings["model"] = time.perf_counter() - t
    keypoints_table = scored.keypoints[0]
    keypoints_input = P.apply(P.invert(transform), keypoints_table)

    length, width = P.tool_extent(tool_table)
    names = ("grasp", "function", "effect")
    direction = keypoints_table[2, :2] - keypoints_table[1, :2]
    direction /= max(np.linalg.norm(direction), 1e-12)
    record.update({
        "points": counts,
        "table_from_input": transform.tolist(),
        "tool": {"length_m": length, "width_m": width, "height_m": float(np.percentile(tool_table[:, 2], 95)),
                 "scale_note": _scale_note(length)},
        "keypoints": {
            "table": {n: keypoints_table[i].tolist() for i, n in enumerate(names)},
            "input": {n: keypoints_input[i].tolist() for i, n in enumerate(names)},
        },
        "effect_direction_table": direction.tolist(),
        "score": float(scored.scores[0]),
        "score_note": "the evaluator's probability that these keypoints succeed at the task in simulation",
        "candidates": int(len(scored.scores)),
    })
    keypoints_px = None
    if capture.kind == "depth":
        keypoints_px = P.project(keypoints_input, capture.intrinsics)
        h, w = capture.depth.shape
        record["keypoints"]["pixels"] = {n: keypoints_px[i].tolist() for i, n in enumerate(names)}
        record["image"] = {"width": w, "height": h, "intrinsics": dict(zip(("fx", "fy", "cx", "cy"),
                                                                          capture.intrinsics.as_list(), strict=True)),
                           "depth_scale": capture.depth_scale, "valid_pixels": int(len(capture.points)),
                           "rgb": str(Path(options.rgb).resolve()) if options.rgb is not None else None,
                           "pixel_convention": "u = column, v = row, pixel centres at integers"}
    timings["total"] = time.perf_counter() - start
    record["seconds"] = {k: round(v, 4) for k, v in timings.items()}
    return Prediction(capture, record, tool_table, keypoints_table, tool_px, colour_px, keypoints_px, table_xy,
                      timings)


def _recovered_points(capture: Capture, plane: P.Plane, mask: np.ndarray) -> np.ndarray:
    """Input-frame points of colour-recovered pixels: on the table plane, lifted to the measured
    height where the depth saw them above it (it mostly did not: that is why they are recovered)."""
    pixels = np.argwhere(mask)
    if len(pixels) == 0:
        return np.zeros((0, 3))
    on_plane = P.pixels_on_plane(pixels, plane, capture.intrinsics)
    measured = capture.depth[pixels[:, 0], pixels[:, 1]]
    lift = np.zeros(len(pixels))
    ok = np.isfinite(measured)
    if ok.any():
        rays = on_plane[ok] / on_plane[ok, 2:3]
        lift[ok] = np.maximum(plane.height(rays * measured[ok, None]), 0.0)
    return on_plane + lift[:, None] * plane.normal


def _tilt(normal: np.ndarray) -> float:
    """Angle (deg) between the camera's optical axis and the table's normal."""
    return float(np.degrees(np.arccos(np.clip(-normal[2], -1.0, 1.0))))


def _scale_note(length: float) -> str:
    low, high = SIM_CLOUD_LENGTH
    where = "within" if low <= length <= high else ("below" if length < low else "above")
    return (f"the tool is {length:.3f} m long, {where} the {low:.2f}-{high:.2f} m of the simulated training tools' "
            "clouds; it is not rescaled")


# ---------------------------------------------------------------------------------------- drawing

GRASP_COLOUR, FUNCTION_COLOUR, TOOL_COLOUR, COLOUR_COLOUR = "#39ff14", "#ff8c00", "#00bfff", "#d452ff"


def draw(prediction: Prediction, ax, legend: bool = True, title: bool = True) -> None:
    """Draw the prediction on a matplotlib axis (the overlay.png's picture)."""
    if prediction.capture.kind == "depth":
        _draw_image(prediction, ax, legend)
    else:
        _draw_cloud(prediction, ax, legend)
    if title:
        rec = prediction.record
        ax.set_title(f"{Path(rec['input']).name}  ·  {rec['task']}  ·  score {rec['score']:.2f}\n"
                     f"{rec['points']['tool']} tool points, {rec['tool']['length_m'] * 100:.0f} x "
                     f"{rec['tool']['width_m'] * 100:.0f} cm", fontsize=8)


def _legend_handles(tool: list):
    from matplotlib.lines import Line2D

    return tool + [
        Line2D([], [], marker="o", ls="", markersize=8, markerfacecolor="none", markeredgecolor=GRASP_COLOUR,
               markeredgewidth=2, label="grasp point"),
        Line2D([], [], marker="*", ls="", markersize=11, color=FUNCTION_COLOUR, markeredgecolor="k",
               markeredgewidth=0.5, label="function point"),
        Line2D([], [], marker=">", ls="-", color=FUNCTION_COLOUR, lw=2, label="effect direction")]


def _draw_keypoints(ax, g, f, e) -> None:
    ax.annotate("", xy=e, xytext=f, arrowprops={"arrowstyle": "-|>", "color": FUNCTION_COLOUR, "lw": 2.2,
                                                "mutation_scale": 14, "shrinkA": 0, "shrinkB": 0})
    ax.scatter(*g, marker="o", s=90, facecolors="none", edgecolors="k", linewidths=3.5, zorder=5)
    ax.scatter(*g, marker="o", s=90, facecolors="none", edgecolors=GRASP_COLOUR, linewidths=2, zorder=6)
    ax.scatter(*f, marker="*", s=190, c=FUNCTION_COLOUR, edgecolors="k", linewidths=0.6, zorder=6)


def _draw_image(prediction: Prediction, ax, legend: bool) -> None:
    from scipy import ndimage

    cap = prediction.capture
    if cap.rgb is not None:
        background = cap.rgb
    else:
        import matplotlib

        depth = cap.depth
        valid = np.isfinite(depth)
        near = prediction.tool_px if prediction.tool_px.any() else valid
        low, high = np.nanpercentile(np.where(near, depth, np.nan), 1), np.nanpercentile(depth, 60)
        normed = np.clip((depth - low) / max(high - low, 1e-6), 0, 1)
        background = (matplotlib.colormaps["viridis"](np.where(valid, normed, 0.0))[..., :3] * 255).astype(np.uint8)
        background[~valid] = 0
    ax.imshow(background, interpolation="nearest")
    depth_mask = ndimage.binary_closing(prediction.tool_px, iterations=1)
    colour_mask = prediction.colour_px if prediction.colour_px is not None else np.zeros_like(depth_mask)
    colour_mask = colour_mask & ~depth_mask
    overlay = np.zeros(depth_mask.shape + (4,))
    for mask, hex_colour in ((depth_mask, TOOL_COLOUR), (colour_mask, COLOUR_COLOUR)):
        rgb = np.array([int(hex_colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
        overlay[mask, :3], overlay[mask, 3] = rgb, 0.4
    ax.imshow(overlay, interpolation="nearest")
    outline = ndimage.binary_fill_holes(depth_mask | colour_mask)
    ax.contour(outline, levels=[0.5], colors="white", linewidths=0.8)
    g, f, e = prediction.keypoints_px
    _draw_keypoints(ax, g, f, e)
    # show the tool with a margin, keeping the image's aspect
    rows, cols = np.nonzero(outline)
    lo = np.minimum([cols.min(), rows.min()], np.min(prediction.keypoints_px, axis=0))
    hi = np.maximum([cols.max(), rows.max()], np.max(prediction.keypoints_px, axis=0))
    centre, half = (lo + hi) / 2, max(hi - lo) / 2 * 1.25 + 25
    h, w = background.shape[:2]
    half = min(half, w / 2, h / 2)
    cx, cy = np.clip(centre[0], half, w - half), np.clip(centre[1], half, h - half)
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy + half, cy - half)
    ax.set_xticks([])
    ax.set_yticks([])
    if legend:
        from matplotlib.patches import Patch

        tool = [Patch(facecolor=TOOL_COLOUR, alpha=0.5, edgecolor="white", label="tool (from depth)")]
        if colour_mask.any():
            tool.append(Patch(facecolor=COLOUR_COLOUR, alpha=0.5, edgecolor="white", label="tool (from colour)"))
        ax.legend(handles=_legend_handles(tool), loc="lower left", fontsize=6.5, framealpha=0.85)


def _draw_cloud(prediction: Prediction, ax, legend: bool) -> None:
    tool = prediction.tool_table
    if prediction.table_xy is not None:
        lo, hi = tool[:, :2].min(axis=0) - 0.08, tool[:, :2].max(axis=0) + 0.08
        near = np.all((prediction.table_xy >= lo) & (prediction.table_xy <= hi), axis=1)
        ax.scatter(prediction.table_xy[near, 0], prediction.table_xy[near, 1], s=1, c="#c8c8c8", label="table")
    order = np.argsort(tool[:, 2])
    art = ax.scatter(tool[order, 0], tool[order, 1], s=2, c=tool[order, 2] * 100, cmap="viridis")
    bar = ax.figure.colorbar(art, ax=ax, fraction=0.04, pad=0.02)
    bar.set_label("height above the table (cm)", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    g, f, e = prediction.keypoints_table[:, :2]
    _draw_keypoints(ax, g, f, e)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, table frame)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    if legend:
        from matplotlib.lines import Line2D

        tool = [Line2D([], [], marker="o", ls="", markersize=5, color=_viridis_mid(), label="tool points")]
        if prediction.table_xy is not None:
            tool.append(Line2D([], [], marker="o", ls="", markersize=5, color="#c8c8c8", label="table points"))
        ax.legend(handles=_legend_handles(tool), loc="best", fontsize=6.5, framealpha=0.85)


def _viridis_mid():
    import matplotlib

    return matplotlib.colormaps["viridis"](0.6)


def overlay_png(prediction: Prediction) -> bytes:
    """The overlay picture as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 4.4) if prediction.capture.kind == "depth" else (5.2, 4.4), dpi=100)
    try:
        draw(prediction, ax)
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png")
    finally:
        plt.close(fig)
    return buffer.getvalue()


# ----------------------------------------------------------------------------------------- output

def check_out_dir(out: Path) -> Path:
    """The output folder can be made (or exists as a writable folder), checked before any work."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise KetoError(f"--out {out} exists and is not a folder")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise KetoError(f"--out {out}: {probe} is not a folder")
    if not os.access(probe, os.W_OK):
        raise KetoError(f"--out {out}: {probe} is not writable")
    return out


def write(prediction: Prediction, out: Path) -> list[Path]:
    """Write keypoints.json, overlay.png and tool.ply into ``out``, each via a temporary file."""
    png = overlay_png(prediction)  # drawn first: a failure here leaves nothing behind
    body = (json.dumps(prediction.record, indent=2) + "\n").encode()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp_ply = out / f".tool.ply.{os.getpid()}.tmp"
    P.write_ply(tmp_ply, prediction.tool_table)
    staged = [(tmp_ply, out / "tool.ply")]
    for name, data in (("keypoints.json", body), ("overlay.png", png)):
        tmp = out / f".{name}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        staged.append((tmp, out / name))
    for tmp, final in staged:
        tmp.replace(final)
    return [final for _, final in staged]


def one_line(prediction: Prediction, out: Path) -> str:
    rec = prediction.record
    kp = rec["keypoints"]["pixels" if "pixels" in rec["keypoints"] else "table"]
    fmt = (lambda v: f"({v[0]:.0f}, {v[1]:.0f}) px") if "pixels" in rec["keypoints"] else \
        (lambda v: f"({v[0]:.3f}, {v[1]:.3f}, {v[2]:.3f}) m")
    return (f"{rec['task']}: {rec['points']['tool']} tool points, grasp {fmt(kp['grasp'])}, function "
            f"{fmt(kp['function'])}, score {rec['score']:.2f} ({rec['seconds']['total']:.1f} s); wrote {out}/"
            f"{{{','.join(FILES)}}}")


def run_cli(args) -> int:
    """``keto predict``: parse the flags, run, write, print one line."""
    options = Options(task=args.task, checkpoint=Path(args.checkpoint) if args.checkpoint else None,
                      intrinsics=P.Intrinsics.parse(args.intrinsics) if args.intrinsics is not None else None,
                      depth_scale=args.depth_scale, rgb=Path(args.rgb) if args.rgb is not None else None,
                      seed=args.seed, min_height=args.min_height, colour=not args.depth_only,
                      tool_only=args.tool_only, candidates=args.candidates)
    out = check_out_dir(args.out)
    validate(options)
    prediction = predict(Path(args.input), options)
    try:
        write(prediction, out)
    except OSError as err:
        raise KetoError(f"cannot write to {out}: {err.strerror or err}") from None
    print(one_line(prediction, out))
    return 0
