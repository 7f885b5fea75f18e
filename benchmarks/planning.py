"""Planning time per observation, cloud -> action, on one core.

    .venv/bin/python benchmarks/planning.py --task push --policy heuristic --episodes 30
    .venv/bin/python benchmarks/planning.py --task push --policy keto --checkpoint runs/selfsup-push/model-2

Observations come from real resets; the timed part is what a policy does per observation:
keypoints (heuristic rules, or 256 CVAE proposals scored by the evaluator), grasp candidates and
selection, and the action QP. Prints the median and percentiles in milliseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push")
    parser.add_argument("--policy", default="heuristic")
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import torch

    torch.set_num_threads(1)
    from keto.env import KetoEnv
    from keto.evaluation import policy_rng
    from keto.grasping import sample_grasps, select_grasp
    from keto.methods import make_policy

    env = KetoEnv(args.task, "test/hammer")
    policy = make_policy(args.policy, args.task, args.checkpoint)
    observations = [env.reset(seed=i)[0] for i in range(args.episodes)]
    policy.act(observations[0], policy_rng(0))  # warm-up (imports, first allocations)
    total, keypoints_ms, grasp_ms = [], [], []
    for i, obs in enumerate(observations):
        rng = policy_rng(i)
        start = time.perf_counter()
        kp = policy.keypoints(obs, rng)
        mid = time.perf_counter()
        select_grasp(sample_grasps(obs["points"], policy_rng(i)), kp.grasp)
        grasp_end = time.perf_counter()
        policy.action_for(kp, obs, rng)
        end = time.perf_counter()
        keypoints_ms.append(1000 * (mid - start))
        grasp_ms.append(1000 * (grasp_end - mid))
        # keypoints + the policy's own grasp selection and QP (the grasp timing above is a separate probe)
        total.append(1000 * (mid - start + end - grasp_end))
    report = {"task": args.task, "policy": args.policy, "episodes": args.episodes,
              "total_ms": {"median": float(np.median(total)), "p90": float(np.percentile(total, 90))},
              "keypoints_ms": {"median": float(np.median(keypoints_ms))},
              "grasp_candidates_ms": {"median": float(np.median(grasp_ms))}}
    print(f"{args.task} / {args.policy}: planning per observation on one core: median {report['total_ms']['median']:.1f} ms "
          f"(p90 {report['total_ms']['p90']:.1f} ms); keypoints {report['keypoints_ms']['median']:.1f} ms, "
          f"grasp candidates + selection {report['grasp_candidates_ms']['median']:.1f} ms")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
