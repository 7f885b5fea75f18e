"""Make docs/real/: ``keto predict`` on the seven real Kinect v2 captures for hammer, push and reach.

Run from the repository root (about a minute on one core):

    .venv/bin/python docs/real/make_figures.py CAPTURES_DIR

CAPTURES_DIR holds the KETO authors' seven captures (StanfordVL/keto @44147b7, keypoints/keto_images)
as keto_NAME_depth.npy (depth in 10 m units, hence ``--depth-scale 10``) and keto_NAME_rgb.npy;
the intrinsics are the Kinect v2's, keto predict's default. Each of the 21 runs is the
plain command line, e.g.

    keto predict --task hammer CAPTURES_DIR/keto_hammer_1_depth.npy --depth-scale 10 \\
        --rgb CAPTURES_DIR/keto_hammer_1_rgb.npy --out OUT

Its overlay.png is copied (as a 256-colour PNG) to docs/real/NAME-TASK.png and summary.json keeps the
numbers of every run; real-captures.png draws the same predictions (same options, same seed, through
keto.predict.predict) in one grid: rows captures, columns tasks.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from PIL import Image  # noqa: E402

from keto.cli import main  # noqa: E402

HERE = Path(__file__).resolve().parent
CAPTURES = ("crimper_large", "fork", "gluegun", "hammer_1", "holder", "powerdrill", "wooden_saw")
TASKS = ("hammer", "push", "reach")


def run(captures: Path) -> None:
    summary = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in CAPTURES:
            for task in TASKS:
                out = Path(tmp) / f"{name}-{task}"
                argv = ["predict", "--task", task, str(captures / f"keto_{name}_depth.npy"), "--depth-scale", "10",
                        "--rgb", str(captures / f"keto_{name}_rgb.npy"), "--out", str(out)]
                code = main(argv)
                if code != 0:
                    raise SystemExit(f"keto {' '.join(argv)} failed with status {code}")
                _save_small(out / "overlay.png", HERE / f"{name}-{task}.png")
                record = json.loads((out / "keypoints.json").read_text())
                summary.append({"capture": name, "task": task, "score": round(record["score"], 3),
                                "points": record["points"], "plane_rms_mm": round(1000 * record["plane"]["rms_m"], 2),
                                "table_distance_m": round(record["plane"]["coefficients"][3], 3),
                                "tilt_deg": round(record["plane"]["tilt_deg"], 2),
                                "tool_length_m": round(record["tool"]["length_m"], 3),
                                "tool_width_m": round(record["tool"]["width_m"], 3),
                                "tool_height_m": round(record["tool"]["height_m"], 3),
                                "keypoints_px": {k: [round(v, 1) for v in uv]
                                                 for k, uv in record["keypoints"]["pixels"].items()},
                                "seconds": record["seconds"]["total"]})
    (HERE / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    grid(captures)


def _save_small(source: Path, target: Path) -> None:
    """A 256-colour (octree) palette copy: a fifth of the bytes, markers keep their colours."""
    with Image.open(source) as image:
        image.convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(target, optimize=True)


def grid(captures: Path) -> None:
    """The paper-style figure: the same predictions (same options, same seed) drawn in one grid."""
    from matplotlib.patches import Patch

    from keto.predict import Options, _legend_handles, draw, predict

    fig, axes = plt.subplots(len(CAPTURES), len(TASKS), figsize=(2.6 * len(TASKS), 2.6 * len(CAPTURES) + 0.5),
                             dpi=110)
    for i, name in enumerate(CAPTURES):
        for j, task in enumerate(TASKS):
            options = Options(task=task, depth_scale=10.0, rgb=captures / f"keto_{name}_rgb.npy")
            prediction = predict(captures / f"keto_{name}_depth.npy", options)
            ax = axes[i, j]
            draw(prediction, ax, legend=False, title=False)
            ax.text(0.03, 0.04, f"score {prediction.record['score']:.2f}", transform=ax.transAxes, fontsize=7,
                    color="white", bbox={"facecolor": "black", "alpha": 0.5, "pad": 1.5, "lw": 0})
            if i == 0:
                ax.set_title(task, fontsize=12, fontweight="bold")
            if j == 0:
                ax.set_ylabel(name.replace("_", " "), fontsize=10)
    tool = [Patch(facecolor="#00bfff", alpha=0.5, label="tool (from depth)"),
            Patch(facecolor="#d452ff", alpha=0.5, label="tool (from colour)")]
    fig.legend(handles=_legend_handles(tool), loc="lower center", ncol=5, fontsize=7.5, frameon=False)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    fig.savefig(HERE / "real-captures.tmp.png")
    plt.close(fig)
    _save_small(HERE / "real-captures.tmp.png", HERE / "real-captures.png")
    (HERE / "real-captures.tmp.png").unlink()


if __name__ == "__main__":
    if len(sys.argv) != 2 or not Path(sys.argv[1]).is_dir():
        sys.exit("usage: make_figures.py CAPTURES_DIR (a folder with the keto_NAME_depth.npy / _rgb.npy captures)")
    run(Path(sys.argv[1]))
