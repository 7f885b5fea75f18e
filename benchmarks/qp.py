"""Time keto.optimize.solve_pose against cvxpy on the same keypoint QP.

    .venv/bin/python benchmarks/qp.py [--json PATH] [--quick]

Four cases, all with a hammer-like tool (grasp (0.5, -0.2), function (0.7, -0.2), effect +y):
  unconstrained   no constraints, target (0.74, 0.1), force +x (the closed form)
  box inactive    the default Panda workspace box, not binding (closed form + feasibility check)
  1 active        as unconstrained, box y <= 0.25: y_max binds (the active-set path, one line)
  2 active        force at 45 deg, box x >= 0.62, y <= 0.22 and a 12 cm stand-off from (0.7, 0.3):
                  x_min and the stand-off bind (the active-set path, a vertex)

For each: keto's active-set path and its Clarabel path (median per call, microseconds, batches of
calls), cvxpy build + solve (a new Problem per call) and cvxpy Parameter re-solve (one DPP problem,
parameters updated per call), both with Clarabel (the test oracle's solver) and with cvxpy's default
for this QP (OSQP, whose stdout chatter is silenced at the file-descriptor level). The speed-up is
cvxpy's time over keto's active-set time. The script also checks that every method returns the same z.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import cvxpy as cp
import numpy as np

from keto.keypoints import Keypoints
from keto.optimize import DEFAULT_WORKSPACE, Workspace, build_constraints, build_qp, solve_pose

HAMMER = Keypoints(np.array([0.5, -0.2, 0.02]), 0.0, np.array([0.7, -0.2, 0.02]), np.array([0.7, -0.1, 0.02]))


def cases() -> dict[str, tuple[np.ndarray, np.ndarray, dict]]:
    t = np.array([0.74, 0.1, 0.02])
    return {
        "unconstrained": (t, t + np.array([0.1, 0.0, 0.0]), {}),
        "box inactive": (t, t + np.array([0.1, 0.0, 0.0]), dict(workspace=DEFAULT_WORKSPACE)),
        "1 active": (t, t + np.array([0.1, 0.0, 0.0]), dict(workspace=Workspace(y_max=0.25))),
        "2 active": (t, t + np.array([0.1, 0.1, 0.0]),
                   dict(workspace=Workspace(x_min=0.62, y_max=0.22), obstacles=[np.array([0.7, 0.3, 0.0])],
                        standoff=0.12)),
    }


@contextlib.contextmanager
def quiet_stdout():
    """Silence C-level stdout (OSQP prints 'Polishing not needed' even when not verbose)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)


def median_us(fn, calls: int, batch: int) -> float:
    """Median over batches of the per-call time (us)."""
    fn()                                   # warm up (imports, caches)
    times = []
    for _ in range(max(1, calls // batch)):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        times.append((time.perf_counter() - t0) / batch)
    return statistics.median(times) * 1e6


def cvxpy_build_solve(Q, b, H, eps, solver):
    def run():
        z = cp.Variable(4)
        cons = [H @ z >= eps] if len(H) else []
        cp.Problem(cp.Minimize(cp.quad_form(z, Q) + b @ z), cons).solve(solver=solver)
        return z.value
    return run


def cvxpy_parametric(Q, b, H, eps, solver):
    z = cp.Variable(4)
    bp = cp.Parameter(4)
    cons = []
    if len(H):
        Hp, ep = cp.Parameter(H.shape), cp.Parameter(len(eps))
        cons = [Hp @ z >= ep]
    prob = cp.Problem(cp.Minimize(cp.quad_form(z, Q) + bp @ z), cons)
    assert prob.is_dpp()

    def run():
        bp.value = b
        if len(H):
            Hp.value, ep.value = H, eps
        prob.solve(solver=solver)
        return z.value
    return run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    args = ap.parse_args(argv)
    n_fast, n_clar, n_cvx = (2000, 200, 20) if args.quick else (50_000, 3000, 300)

    results = []
    for name, (t, r, kw) in cases().items():
        Q, b = build_qp(HAMMER, t, r)
        H, eps, _ = build_constraints(HAMMER, t, r, **kw)
        ref = solve_pose(HAMMER, t, r, **kw)
        row = {"case": name, "active": list(ref.active), "solver_path": ref.solver}
        z_by = {"keto clarabel": solve_pose(HAMMER, t, r, method="clarabel", **kw).z}
        row["keto_active_set_us"] = median_us(lambda t=t, r=r, kw=kw: solve_pose(HAMMER, t, r, **kw), n_fast, 100)
        row["keto_clarabel_us"] = median_us(lambda t=t, r=r, kw=kw: solve_pose(HAMMER, t, r, method="clarabel", **kw),
                                            n_clar, 20)
        for label, solver in (("clarabel", cp.CLARABEL), ("osqp", cp.OSQP)):
            build, param = cvxpy_build_solve(Q, b, H, eps, solver), cvxpy_parametric(Q, b, H, eps, solver)
            with quiet_stdout():
                z_by[f"cvxpy {label}"] = build()
                z_by[f"cvxpy {label} param"] = param()
                row[f"cvxpy_{label}_build_solve_us"] = median_us(build, n_cvx, 5)
                row[f"cvxpy_{label}_param_us"] = median_us(param, n_cvx * 3, 10)
        row["max_abs_dz"] = {k: float(np.max(np.abs(np.asarray(v) - ref.z))) for k, v in z_by.items()}
        results.append(row)

    cols = [("keto active-set", "keto_active_set_us"), ("keto clarabel", "keto_clarabel_us"),
            ("cvxpy+clarabel build+solve", "cvxpy_clarabel_build_solve_us"),
            ("cvxpy+clarabel param", "cvxpy_clarabel_param_us"),
            ("cvxpy+osqp build+solve", "cvxpy_osqp_build_solve_us"), ("cvxpy+osqp param", "cvxpy_osqp_param_us")]
    print(f"keypoint QP, median us per solve (python {platform.python_version()}, cvxpy {cp.__version__}, "
          f"{platform.processor() or platform.machine()})")
    print(f"{'method':<28}" + "".join(f"{r['case']:>16}" for r in results))
    for label, key in cols:
        print(f"{label:<28}" + "".join(f"{r[key]:>16.1f}" for r in results))
    print("speed-up of keto active-set over")
    for label, key in cols[2:]:
        print(f"  {label:<26}" + "".join(f"{r[key] / r['keto_active_set_us']:>15.0f}x" for r in results))
    print("active constraints: " + "; ".join(f"{r['case']}: {', '.join(r['active']) or '-'} ({r['solver_path']})"
                                             for r in results))
    for group in ("clarabel", "osqp"):
        worst = max(v for r in results for k, v in r["max_abs_dz"].items() if group in k)
        print(f"max |z - z_keto| over the {group} methods and all cases: {worst:.1e}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"python": platform.python_version(), "cvxpy": cp.__version__,
                                         "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
