"""Grasp success of cloud-only grasp candidates (:mod:`keto.grasping`), measured in simulation.

For every episode of ``test/hammer`` and ``test/other`` the env is reset, candidates are sampled
from ``obs["points"]`` alone, and one candidate is executed per selection rule:

* ``nearest``: the candidate nearest a uniformly random cloud point (a stand-in for a predicted
  grasp keypoint anywhere on the tool), through :func:`keto.grasping.select_grasp`;
* ``best``: the candidate of highest quality.

Each rule gets its own episode from the same seed (the same tool, pose and cloud: resets are
bit-exact). The action carries the tool only a short way: the ``push`` task with the final pose
at the grasp itself (x_T = grasp xy, theta_T = grasp yaw), so the task motion is a lift, a short
carry down to the table and a 14 cm sweep. ``grasped`` (both fingers on the tool and the tool
off the table after the lift) comes from the env's ``evaluate()`` dict; ``held`` (still held
after the carry) is reported beside it.

    python benchmarks/grasps.py --episodes 30 --json grasps.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from keto.env import KetoEnv
from keto.grasping import MAX_LEVER, NoGraspError, sample_grasps, select_grasp
from keto.stats import wilson_interval

SETS = ("test/hammer", "test/other")
RULES = ("nearest", "best")
TASK = "push"
SEED_BASE = 10_000


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(7, stream))))


def _choose(rule: str, candidates, points: np.ndarray, seed: int) -> int:
    if rule == "best":
        return candidates.best()
    keypoint = points[_rng(seed, 1).integers(len(points))]
    return select_grasp(candidates, keypoint)[1]


def run_set(tools: str, episodes: int, count: int, max_lever: float | None = MAX_LEVER) -> dict:
    env = KetoEnv(TASK, tools)
    timings: list[float] = []
    cpu: list[float] = []
    sizes: list[int] = []
    records: dict[str, list[dict]] = {rule: [] for rule in RULES}
    try:
        for episode in range(episodes):
            seed = SEED_BASE + episode
            obs, info = env.reset(seed=seed)
            points = obs["points"]
            if episode == 0:
                sample_grasps(points, _rng(seed, 0), count=count, max_lever=max_lever)  # warm caches, untimed
            wall, proc = time.perf_counter(), time.process_time()
            candidates = sample_grasps(points, _rng(seed, 0), count=count, max_lever=max_lever)
            timings.append(time.perf_counter() - wall)
            cpu.append(time.process_time() - proc)
            sizes.append(len(candidates))
            for rule in RULES:
                if rule != RULES[0]:
                    obs, _ = env.reset(seed=seed)
                    assert np.array_equal(obs["points"], points), "resets with one seed must be identical"
                record = {"seed": seed, "tool": info["tool"], "candidates": len(candidates)}
                try:
                    index = _choose(rule, candidates, points, seed)
                except NoGraspError:
                    record.update(grasped=False, held=False, failure="no_candidates")
                    records[rule].append(record)
                    continue
                pose = candidates.poses[index]
                action = candidates.action(index, pose[:2], pose[3])
                _, _, _, _, result = env.step(action)
                record.update(pose=pose.tolist(), quality=float(candidates.quality[index]),
                              width=float(candidates.widths[index]), grasped=bool(result["grasped"]),
                              held=bool(result["grasped"] and result["held"]), failure=result["failure"])
                records[rule].append(record)
    finally:
        env.close()
    summary = {}
    for rule, recs in records.items():
        grasped = sum(r["grasped"] for r in recs)
        held = sum(r["held"] for r in recs)
        summary[rule] = {
            "episodes": len(recs), "grasped": grasped, "grasp_rate": grasped / max(len(recs), 1),
            "grasp_interval": wilson_interval(grasped, len(recs)), "held": held,
            "held_rate": held / max(len(recs), 1), "held_interval": wilson_interval(held, len(recs)),
            "failures": dict(Counter(r["failure"] for r in recs if not r["grasped"])),
        }
    ms, cpu_ms = 1000 * np.array(timings), 1000 * np.array(cpu)
    return {"tools": tools, "episodes": episodes, "max_lever": max_lever, "summary": summary, "records": records,
            "sample_ms": {"mean": float(ms.mean()), "median": float(np.median(ms)),
                          "p90": float(np.percentile(ms, 90)), "max": float(ms.max()),
                          "cpu_median": float(np.median(cpu_ms))},
            "candidates": {"mean": float(np.mean(sizes)), "min": int(np.min(sizes))}}


def report_lines(result: dict) -> list[str]:
    t, c = result["sample_ms"], result["candidates"]
    lever = "off" if result["max_lever"] is None else f"{result['max_lever']:.2f} m"
    lines = [f"{result['tools']} ({result['episodes']} episodes, task {TASK}, final pose = grasp pose, "
             f"max lever {lever})",
             f"  sample_grasps: mean {t['mean']:.1f} ms, median {t['median']:.1f} ms, p90 {t['p90']:.1f} ms, "
             f"max {t['max']:.1f} ms wall (median CPU {t['cpu_median']:.1f} ms); "
             f"candidates mean {c['mean']:.1f}, min {c['min']}"]
    for rule, s in result["summary"].items():
        lo, hi = s["grasp_interval"]
        hlo, hhi = s["held_interval"]
        failures = ", ".join(f"{k} {v}" for k, v in sorted(s["failures"].items())) or "none"
        lines.append(f"  {rule:8s} grasped {s['grasped']:3d}/{s['episodes']} = {s['grasp_rate']:.2f} "
                     f"[{lo:.2f}, {hi:.2f}]   held after carry {s['held']:3d}/{s['episodes']} = "
                     f"{s['held_rate']:.2f} [{hlo:.2f}, {hhi:.2f}]   failures: {failures}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50, help="episodes per tool set (default 50)")
    parser.add_argument("--count", type=int, default=64, help="candidates per cloud (default 64)")
    parser.add_argument("--max-lever", type=float, default=MAX_LEVER,
                        help=f"sample_grasps max_lever in m (default {MAX_LEVER}); 0 turns the check off")
    parser.add_argument("--json", type=Path, help="write the full results here")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    started = time.perf_counter()
    results = []
    for tools in SETS:
        result = run_set(tools, args.episodes, args.count, args.max_lever or None)
        results.append(result)
        print("\n".join(report_lines(result)), flush=True)
    print(f"({time.perf_counter() - started:.0f} s on {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, one process; 95% Wilson intervals)")
    if args.json:
        args.json.write_text(json.dumps({"sets": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
