"""Where the predicted keypoints sit on the tools' labelled parts, per task (for docs/grid/README.md).

    .venv/bin/python docs/grid/part_stats.py --tools test/hammer --count 50

Rows are built as in ``keto render --grid`` (row i: seed SEED+i, tool i), but without pictures.
For each task it prints, over the rows:

* grasp / function on: the share of points whose nearest tool surface belongs to the handle,
  the head or another part (generated tools have labelled parts; the policy never sees them);
* position along the handle: -1 = the handle's free end, +1 = its head end (mean, and the share
  in the outer quarters);
* effect vs handle: |cos| of the effect direction with the handle axis (1 = along the handle,
  0 = across it), and the share pointing toward the head side of the handle.
"""

from __future__ import annotations

import argparse

import numpy as np

from keto.env import KetoEnv
from keto.policies.oracle import _Geometry
from keto.render import predict_grid


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tools", default="test/hammer")
    ap.add_argument("--count", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tasks", default="hammer,push,reach")
    ap.add_argument("--policy", default="keto")
    args = ap.parse_args()
    tasks = args.tasks.split(",")
    rows = predict_grid(tasks, args.policy, args.tools, args.count, args.seed, image=False)
    env = KetoEnv(tasks[0], args.tools)
    stats: dict[str, dict[str, list]] = {t: {k: [] for k in ("g_role", "f_role", "g_t", "f_t", "cos", "toward")}
                                         for t in tasks}
    for row in rows:
        env.reset(seed=row["seed"], options={"tool_index": row["tool_index"]})
        priv = env.privileged()
        geo = _Geometry(priv["tool"], priv["tool_position"], priv["tool_quaternion"])
        roles = [part.role or "part" for part in priv["tool"].parts]
        half = geo.length / 2
        for task in tasks:
            kp = row["cells"][task]
            s = stats[task]
            for name, point in (("g", kp.grasp), ("f", kp.function)):
                nearest = int(np.argmin(np.linalg.norm(geo.points - point[:2], axis=1)))
                s[f"{name}_role"].append(roles[geo.owners[nearest]])
                s[f"{name}_t"].append(float(geo.head_side * geo.along(point[None, :2])[0] / half))
            e = kp.effect[:2] - kp.function[:2]
            e = e / np.linalg.norm(e)
            c = float(e @ (geo.head_side * geo.axis))
            s["cos"].append(abs(c))
            s["toward"].append(c > 0)
    env.close()
    print(f"{args.policy} keypoints on {args.tools}, {args.count} tools (seeds {args.seed}-{args.seed + args.count - 1})")
    for task in tasks:
        s = stats[task]
        print(f"\n{task}:")
        for name, label in (("g", "grasp"), ("f", "function")):
            roles = s[f"{name}_role"]
            shares = ", ".join(f"{r} {100 * roles.count(r) / len(roles):.0f}%" for r in ("handle", "head", "part")
                               if roles.count(r))
            t = np.array(s[f"{name}_t"])
            print(f"  {label:8s} on: {shares}; along the handle mean {t.mean():+.2f}, "
                  f"free-end quarter {100 * np.mean(t < -0.5):.0f}%, head-end quarter {100 * np.mean(t > 0.5):.0f}%")
        cos = np.array(s["cos"])
        print(f"  effect   |cos| with the handle axis: median {np.median(cos):.2f}, "
              f"along (>0.7) {100 * np.mean(cos > 0.7):.0f}%, "
              f"across (<0.3) {100 * np.mean(cos < 0.3):.0f}%; toward the head side {100 * np.mean(s['toward']):.0f}%")


if __name__ == "__main__":
    main()
