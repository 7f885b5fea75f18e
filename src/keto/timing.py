"""Speed benchmarks that print figures (never timed unit tests).

``keto bench`` runs episodes in one process pinned to one core and splits the wall time of an
episode into physics stepping, rendering, inverse kinematics (planning) and the rest.

It also measures each episode's **physics-step floor**: the episode's world is built again (same
seed, same tool, the tool settled) and stepped exactly as many times as the episode stepped, at
the same timestep and solver iterations, with nothing else running (no control, callbacks, IK or
rendering). ``wall / floor`` says how much of an episode is spent outside bare physics.
"""

from __future__ import annotations

import os
import platform
from typing import Any

import numpy as np

from keto.evaluation import EvalConfig, Runner, write_json

__all__ = ["episode_benchmark", "write_json"]


def episode_benchmark(task: str, policy: str, tools: str, episodes: int) -> dict[str, Any]:
    """Mean wall time per episode and its split, on one core."""
    config = EvalConfig(task=task, policy=policy, tools=tools, episodes=episodes)
    config.validate()
    pinned = hasattr(os, "sched_setaffinity")
    if pinned:
        cores = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {sorted(cores)[0]})
    try:
        runner = Runner(config)
        runner.episode(0)  # warm caches (part meshes, kinematics client) outside the measurement
        records, floors, steps = [], [], []
        for i in range(episodes):
            records.append(runner.episode(i))
            counts = dict(runner.env.sim.step_counts)
            steps.append(sum(counts.values()))
            floors.append(physics_floor(runner, i, counts))
    finally:
        if pinned:
            os.sched_setaffinity(0, cores)
    seconds = np.array([r["seconds"] for r in records])
    split = {k: float(np.mean([r["timings"].get(k, 0.0) for r in records])) for k in ("physics", "render", "ik", "cloud")}
    split["other"] = float(seconds.mean() - sum(split.values()))
    floor = np.array(floors)
    lines = [f"{task} / {policy} / {tools}: {episodes} episodes on one core ({platform.processor() or platform.machine()})",
             f"  per episode: mean {seconds.mean():.3f} s, median {np.median(seconds):.3f} s, max {seconds.max():.3f} s",
             "  split: " + ", ".join(f"{k} {v * 1000:.0f} ms ({100 * v / seconds.mean():.0f}%)" for k, v in split.items()),
             f"  physics-step floor: mean {floor.mean():.3f} s for {np.mean(steps):.0f} steps "
             f"(the same stepSimulation calls with nothing else); wall / floor {seconds.mean() / floor.mean():.2f}",
             f"  successes {sum(r['success'] for r in records)}/{episodes}"]
    return {"task": task, "policy": policy, "tools": tools, "episodes": episodes,
            "mean_seconds": float(seconds.mean()), "median_seconds": float(np.median(seconds)),
            "max_seconds": float(seconds.max()), "split_seconds": split,
            "floor_seconds": float(floor.mean()), "steps": float(np.mean(steps)),
            "wall_over_floor": float(seconds.mean() / floor.mean()), "lines": lines}


def physics_floor(runner: Runner, index: int, counts: dict[tuple[float, int], int]) -> float:
    """Seconds of episode ``index``'s physics steps (``counts``, per setting) alone, on its own
    world built again (the reset's settling steps are part of ``counts``, so the world is stepped
    from its settled state as often as the whole episode stepped)."""
    env = runner.env
    env.reset(seed=runner.config.seed + index, options={"tool_index": index % len(env.tools)})
    return env.sim.bare_steps(counts)
