"""Running episodes: one at a time, or many across worker processes, with a JSON result.

Episode ``i`` of a run with seed ``S`` uses env seed ``S + i`` and tool ``i mod len(tools)``,
so any single episode can be replayed alone (:func:`run_episode`) and gives the same record,
bit for bit, in any process. The policy draws from its own generator, derived from the same
episode seed, so a policy's randomness never shifts the world's.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from keto import __version__
from keto.errors import KetoError
from keto.policies.base import KeypointPolicy
from keto.stats import wilson_interval


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate.

    Args:
        task: task name.
        policy: policy name.
        tools: tool spec (built-in set such as ``test/hammer`` or a folder).
        episodes: number of episodes.
        seed: seed of episode 0; episode i uses ``seed + i``.
        workers: worker processes (1 runs in this process).
        layout: ``fixed`` or ``random``.
        checkpoint: what a learned policy loads (default: the task's shipped model, where one ships).
        explore: probability that a learned policy tries a lower-ranked candidate.
    """

    task: str = "hammer"
    policy: str = "oracle"
    tools: str = "test/hammer"
    episodes: int = 100
    seed: int = 0
    workers: int = 1
    layout: str = "fixed"
    checkpoint: str | None = None
    explore: float = 0.0

    def validate(self) -> None:
        from keto.methods import get_method, method_names, methods
        from keto.tasks import LAYOUTS, TASKS

        if self.task not in TASKS:
            raise KetoError(f"unknown task {self.task!r} (expected one of {', '.join(TASKS)})")
        if self.policy not in method_names():
            raise KetoError(f"unknown policy {self.policy!r} (expected one of {', '.join(method_names())})")
        if self.layout not in LAYOUTS:
            raise KetoError(f"unknown layout {self.layout!r} (expected one of {', '.join(LAYOUTS)})")
        if self.episodes < 1:
            raise KetoError(f"--episodes must be at least 1, got {self.episodes}")
        if self.workers < 1:
            raise KetoError(f"--workers must be at least 1, got {self.workers}")
        if self.seed < 0:
            raise KetoError(f"--seed must be non-negative, got {self.seed}")
        if not 0.0 <= self.explore <= 1.0:
            raise KetoError(f"--explore must be within [0, 1], got {self.explore}")
        if self.checkpoint is not None and not get_method(self.policy).trains:
            learned = ", ".join(m.name for m in methods() if m.trains)
            raise KetoError(f"--checkpoint is for the learned policies ({learned}), not {self.policy!r}")


def policy_rng(seed: int) -> np.random.Generator:
    """The policy's generator for the episode with env seed ``seed``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(1,))))


class Runner:
    """An env and a policy, reused across episodes (the world is rebuilt at every reset)."""

    def __init__(self, config: EvalConfig) -> None:
        from keto.env import KetoEnv, measurements
        from keto.methods import make_policy

        self.config = config
        #: what the records keep besides success, grasp and failure: everything the task declares
        self.measurements = measurements(config.task)
        self.env = KetoEnv(config.task, config.tools, layout=config.layout)
        self.policy = make_policy(config.policy, config.task, config.checkpoint, config.explore)
        if self.policy.privileged and not all(t.labelled for t in self.env.tools):
            unlabelled = next(t.name for t in self.env.tools if not t.labelled)
            raise KetoError(f"the {config.policy} policy needs tools with labelled parts; {unlabelled!r} has none")

    def episode(self, index: int, keep_data: bool = False) -> dict[str, Any]:
        """Run episode ``index``; with ``keep_data`` the record also holds the observation,
        the keypoints (for keypoint policies) and the action, as numpy arrays."""
        cfg = self.config
        seed = cfg.seed + index
        start = time.perf_counter()
        env = self.env
        obs, info = env.reset(seed=seed, options={"tool_index": index % len(env.tools)})
        keypoints = None
        action = np.full(7, np.nan)
        try:
            privileged = env.privileged() if self.policy.privileged else None
            rng = policy_rng(seed)
            if isinstance(self.policy, KeypointPolicy):
                keypoints = self.policy.keypoints(obs, rng, privileged)
                action = self.policy.action_for(keypoints, obs, rng)
            else:
                action = self.policy.act(obs, rng, privileged)
            _, _, _, _, outcome = env.step(action)
        except KetoError:
            raise
        except Exception as err:  # a mishap in one episode must not end the run
            outcome = {"success": False, "grasped": False, "failure": "error",
                       "detail": f"{type(err).__name__}: {err}"}
        record: dict[str, Any] = {"episode": index, "seed": seed, "tool": info["tool"],
                                  "success": bool(outcome["success"]), "grasped": bool(outcome["grasped"]),
                                  "failure": outcome["failure"]}
        for m in self.measurements:
            if m.name in outcome:
                record[m.name] = _plain(outcome[m.name])
        record["seconds"] = time.perf_counter() - start
        record["timings"] = {k: float(v) for k, v in env.sim.timings.items()}
        if keep_data:
            record["points"] = obs["points"]
            record["target"] = obs["target"]
            record["receiver"] = obs["receiver"]
            record["action"] = np.asarray(action, dtype=np.float64)
            record["keypoints"] = keypoints.as_array() if keypoints is not None else np.full((3, 3), np.nan)
            record["grasp_yaw"] = keypoints.grasp_yaw if keypoints is not None else float(action[3])
            record["policy"] = self.policy.name
            record["policy_version"] = self.policy.version
        return record


def run_episode(config: EvalConfig, index: int) -> dict[str, Any]:
    """Replay episode ``index`` of a run alone."""
    return Runner(config).episode(index)


_WORKER: Runner | None = None


def _init_worker(config: EvalConfig) -> None:
    global _WORKER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER = Runner(config)


def _worker_episode(index: int) -> dict[str, Any]:
    assert _WORKER is not None
    return _WORKER.episode(index)


def run(config: EvalConfig, progress: bool = True, start: int = 0) -> dict[str, Any]:
    """Run episodes ``start .. config.episodes - 1`` of ``config`` and return their result (see
    :func:`summarise`). ``start > 0`` extends an earlier run of the first ``start`` episodes: the
    records are the ones a single run of all episodes would have made."""
    config.validate()
    if not 0 <= start < config.episodes:
        raise KetoError(f"start must be within [0, {config.episodes}), got {start}")
    runner = Runner(config)  # fails fast on a bad tool spec or policy before any worker starts
    indices = range(start, config.episodes)
    bar = _progress(config, progress, len(indices))
    records: list[dict[str, Any]] = []
    start = time.perf_counter()
    if config.workers == 1:
        for i in indices:
            records.append(runner.episode(i))
            bar.update(1)
            bar.set_postfix(success=f"{sum(r['success'] for r in records)}/{len(records)}")
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(config.workers, initializer=_init_worker, initargs=(config,)) as pool:
            for record in pool.imap(_worker_episode, indices, chunksize=1):
                records.append(record)
                bar.update(1)
                bar.set_postfix(success=f"{sum(r['success'] for r in records)}/{len(records)}")
    bar.close()
    wall = time.perf_counter() - start
    return summarise(config, records, wall)


def summarise(config: EvalConfig, records: list[dict[str, Any]], wall: float) -> dict[str, Any]:
    """The result document: totals, the Wilson interval, grasp rate, speed and every record."""
    n = len(records)
    successes = sum(r["success"] for r in records)
    grasped = sum(r["grasped"] for r in records)
    lo, hi = wilson_interval(successes, n)
    failures: dict[str, int] = {}
    for r in records:
        if r["failure"] is not None:
            failures[r["failure"]] = failures.get(r["failure"], 0) + 1
    timing_keys = sorted({k for r in records for k in r.get("timings", {})})
    mean_timings = {k: float(np.mean([r.get("timings", {}).get(k, 0.0) for r in records])) for k in timing_keys}
    return {
        "keto_version": __version__,
        "config": asdict(config),
        "task": config.task, "policy": config.policy, "tools": config.tools, "layout": config.layout,
        "episodes": n, "seed": config.seed, "workers": config.workers,
        "successes": successes, "success_rate": successes / n if n else 0.0, "ci95": [lo, hi],
        "grasp_success_rate": grasped / n if n else 0.0,
        "success_given_grasp": successes / grasped if grasped else 0.0,
        "failures": failures,
        "wall_seconds": wall, "episodes_per_second": n / wall if wall > 0 else 0.0,
        "mean_episode_seconds": float(np.mean([r["seconds"] for r in records])) if records else 0.0,
        "mean_timings": mean_timings,
        "records": records,
    }


def one_line(result: dict[str, Any]) -> str:
    lo, hi = result["ci95"]
    return (f"{result['task']} / {result['policy']} / {result['tools']}: {result['successes']}/{result['episodes']} "
            f"succeeded = {100 * result['success_rate']:.1f}% (95% CI {100 * lo:.1f}-{100 * hi:.1f}%), "
            f"grasp {100 * result['grasp_success_rate']:.1f}%, {result['episodes_per_second']:.2f} episodes/s")


def write_json(result: dict[str, Any], path: Path) -> None:
    """Write atomically: a crash mid-write never leaves a half file in place of a good one."""
    path = Path(path)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(result, indent=2, default=_plain) + "\n")
    os.replace(tmp, path)


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _progress(config: EvalConfig, enabled: bool, total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc=f"{config.task}/{config.policy}", unit="ep", disable=not enabled,
                dynamic_ncols=True, leave=False)
