"""Success rates of policies per task and tool family, as a Markdown table plus JSON.

    .venv/bin/python benchmarks/success_rates.py --policies oracle --tasks hammer,push,reach,pull \
        --families hammer,other --episodes 100 --workers 2 --out out/bench-oracle

Each cell is one ``keto evaluate`` run (same seeds for every policy), written to
``OUT/<task>-<policy>-<family>.json``; existing cells are reused, so an interrupted run resumes.
``OUT/table.md`` and ``OUT/summary.json`` gather them.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from keto.evaluation import EvalConfig, run, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", default="oracle")
    parser.add_argument("--tasks", default="hammer,push,reach,pull")
    parser.add_argument("--families", default="hammer,other")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cells = []
    start = time.perf_counter()
    for task in args.tasks.split(","):
        for policy in args.policies.split(","):
            for family in args.families.split(","):
                path = args.out / f"{task}-{policy}-{family}.json"
                if path.exists():
                    result = json.loads(path.read_text())
                else:
                    result = run(EvalConfig(task=task, policy=policy, tools=f"test/{family}", episodes=args.episodes,
                                            seed=args.seed, workers=args.workers))
                    write_json(result, path)
                cells.append({k: result[k] for k in ("task", "policy", "tools", "episodes", "successes",
                                                     "success_rate", "ci95", "grasp_success_rate", "failures",
                                                     "episodes_per_second")})
                print(f"{task:7s} {policy:10s} {family:7s} {result['successes']:4d}/{result['episodes']:<4d} "
                      f"{100 * result['success_rate']:5.1f}%  grasp {100 * result['grasp_success_rate']:5.1f}%",
                      flush=True)
    lines = ["| task | policy | tools | success | 95% CI | grasp | failures |", "|---|---|---|---|---|---|---|"]
    for c in cells:
        lo, hi = c["ci95"]
        failures = ", ".join(f"{k} {v}" for k, v in sorted(c["failures"].items())) or "-"
        lines.append(f"| {c['task']} | {c['policy']} | {c['tools']} | {c['successes']}/{c['episodes']} = "
                     f"{100 * c['success_rate']:.1f}% | {100 * lo:.1f}-{100 * hi:.1f}% | "
                     f"{100 * c['grasp_success_rate']:.1f}% | {failures} |")
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    (args.out / "summary.json").write_text(json.dumps({"cells": cells, "seconds": time.perf_counter() - start},
                                                      indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
