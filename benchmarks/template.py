"""Template matching time: one query against a library of successful training trials, one core.

    .venv/bin/python benchmarks/template.py --data runs/selfsup-hammer/data --templates 600

The library is built from collected dataset folders (only successes become templates); queries
are real clouds from test-tool resets.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a dataset folder or a folder of them")
    parser.add_argument("--templates", type=int, default=600)
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--task", default="hammer")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    from keto.env import KetoEnv
    from keto.policies.template import TemplateLibrary, TemplateMatcher

    library = TemplateLibrary.open(args.data) if args.data.suffix == ".npz" else None
    if library is None:
        folders = sorted(p.parent for p in args.data.rglob("dataset.json"))
        library = TemplateLibrary.from_datasets(folders, max_templates=args.templates)
    start = time.perf_counter()
    matcher = TemplateMatcher(library)
    build = time.perf_counter() - start
    env = KetoEnv(args.task, "test/hammer")
    clouds = [env.reset(seed=i)[0]["points"] for i in range(args.queries)]
    matcher.match(clouds[0])
    times = []
    for cloud in clouds:
        t = time.perf_counter()
        matcher.match(cloud)
        times.append(1000 * (time.perf_counter() - t))
    print(f"{len(library)} templates (index built in {build:.2f} s): query median {np.median(times):.1f} ms, "
          f"p90 {np.percentile(times, 90):.1f} ms, max {np.max(times):.1f} ms on one core")


if __name__ == "__main__":
    main()
