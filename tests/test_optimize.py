"""The keypoint QP (keto.optimize): closed form and active-set solve against cvxpy, rigid-pose recovery."""

from __future__ import annotations

import math
import warnings

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from keto.keypoints import Keypoints
from keto.optimize import (
    DEFAULT_WORKSPACE,
    PoseInfeasibleError,
    Workspace,
    build_constraints,
    build_qp,
    keypoints_to_pose,
    keypoints_to_pose_constrained,
    solve_pose,
    tool_geometry,
)

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
AXES = {"+x": (1.0, 0.0), "-x": (-1.0, 0.0), "+y": (0.0, 1.0), "-y": (0.0, -1.0)}


# -- an independent oracle ----------------------------------------------------------------------

def rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def oracle_qp(kp: Keypoints, target, receiver, scale=None):
    """Q, b built from the derivation (angles through atan2, rotation matrices), not from keto."""
    g, f, e = (np.asarray(v, float)[:2] for v in (kp.grasp, kp.function, kp.effect))
    t, r = np.asarray(target, float)[:2], np.asarray(receiver, float)[:2]
    gamma = math.atan2(*(e - f)[::-1]) - math.atan2(*(g - f)[::-1])
    force = (r - t) / np.linalg.norm(r - t)
    s = 2 * np.linalg.norm(g - f) if scale is None else scale
    w = s * rot(-gamma) @ force
    Q = np.array([[1, 0, -1, 0], [0, 1, 0, -1], [-1, 0, 2, 0], [0, -1, 0, 2]], float)
    return Q, np.concatenate([-w, w - 2 * t])


def oracle_rows(kp, target, receiver, workspace, obstacles, standoff, scale=None):
    """H, eps of the documented constraints, built independently."""
    g, f = np.asarray(kp.grasp, float)[:2], np.asarray(kp.function, float)[:2]
    L = np.linalg.norm(g - f)
    s = 2 * L if scale is None else scale
    k = 2 * L / s
    Q, b = oracle_qp(kp, target, receiver, scale)
    z0 = -0.5 * np.linalg.solve(Q, b)
    g0 = z0[2:] + k * (z0[:2] - z0[2:])            # the unconstrained rigid grasp point
    normals, bounds = [], []
    if workspace is not None:
        normals += [(1, 0), (-1, 0), (0, 1), (0, -1)]
        bounds += [workspace.x_min, -workspace.x_max, workspace.y_min, -workspace.y_max]
    for o in obstacles:
        n = (g0 - o[:2]) / np.linalg.norm(g0 - o[:2])
        normals.append(n)
        bounds.append(n @ o[:2] + standoff)
    if not normals:
        return np.zeros((0, 4)), np.zeros(0)
    a = np.array(normals, float)
    return np.hstack([k * a, (1 - k) * a]), np.array(bounds, float)


def cvxpy_solve(Q, b, H=None, eps=None):
    z = cp.Variable(4)
    cons = []
    if H is not None and len(H):
        n = np.linalg.norm(H, axis=1)               # unit rows: the same half-spaces, better scaled
        cons = [(H / n[:, None]) @ z >= eps / n]
    prob = cp.Problem(cp.Minimize(cp.quad_form(z, Q) + b @ z), cons)
    # Clarabel with tight tolerances first (an interior-point method converges slowly on weakly
    # active constraints); they occasionally stall on badly scaled rows (k = 2L/s large), and then
    # Clarabel's defaults or SCS decide
    for solver, opts in ((cp.CLARABEL, dict(tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, tol_ktratio=1e-10)),
                         (cp.CLARABEL, {}), (cp.SCS, dict(eps_abs=1e-10, eps_rel=1e-10, max_iters=200_000))):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                prob.solve(solver=solver, **opts)
            except cp.SolverError:
                continue
        if prob.status in (cp.OPTIMAL, cp.INFEASIBLE):
            break
    return prob.status, (None if z.value is None else np.asarray(z.value))


def apply_pose(kp: Keypoints, sol) -> np.ndarray:
    """(3, 2): grasp, function, effect xy after turning the tool by sol.turn about the grasp point
    and moving the grasp point to sol.grasp_xy."""
    pts = np.array([np.asarray(v, float)[:2] for v in (kp.grasp, kp.function, kp.effect)])
    return sol.grasp_xy + (pts - pts[0]) @ rot(sol.turn).T


def angle_between(u, v) -> float:
    return abs(math.atan2(u[0] * v[1] - u[1] * v[0], u @ v))


# -- strategies ---------------------------------------------------------------------------------

coord = st.floats(-1.0, 1.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


@st.composite
def tools(draw) -> Keypoints:
    g = np.array([draw(coord), draw(coord), draw(st.floats(0.0, 0.1))])
    L, phi = draw(st.floats(0.05, 0.5)), draw(angle)
    E, psi = draw(st.floats(0.02, 0.3)), draw(angle)
    f = g + np.array([L * math.cos(phi), L * math.sin(phi), draw(st.floats(-0.02, 0.02))])
    e = f + np.array([E * math.cos(psi), E * math.sin(psi), 0.0])
    return Keypoints(g, draw(angle), f, e)


@st.composite
def tasks(draw) -> tuple[np.ndarray, np.ndarray]:
    kind = draw(st.sampled_from(["free", "ty=0", "tx=0"]))
    t = np.array([draw(st.floats(0.3, 0.9)), draw(st.floats(-0.4, 0.4)), 0.02])
    if kind == "ty=0":
        t[1] = 0.0
    elif kind == "tx=0":
        t[0] = 0.0
    d = draw(st.one_of(st.sampled_from(list(AXES.values())), angle.map(lambda a: (math.cos(a), math.sin(a)))))
    rho = draw(st.floats(0.01, 1.0))
    return t, t + rho * np.array([d[0], d[1], 0.0])


# -- (a, b) unconstrained -----------------------------------------------------------------------

@SETTINGS
@given(kp=tools(), task=tasks(), scale=st.one_of(st.none(), st.sampled_from([0.001, 0.01, 0.1])))
def test_unconstrained_matches_cvxpy_and_closed_form(kp, task, scale):
    t, r = task
    Q, b = oracle_qp(kp, t, r, scale)
    Qk, bk = build_qp(kp, t, r, force_scale=scale)
    np.testing.assert_allclose(Qk, Q, atol=1e-14)
    np.testing.assert_allclose(bk, b, atol=1e-12)
    sol = solve_pose(kp, t, r, force_scale=scale)
    status, z = cvxpy_solve(Q, b)
    assert status == cp.OPTIMAL and sol.status == "optimal" and sol.active == ()
    np.testing.assert_allclose(sol.z, z, atol=1e-6)
    np.testing.assert_allclose(sol.z, -0.5 * np.linalg.solve(Q, b), atol=1e-12)


@SETTINGS
@given(kp=tools(), task=tasks(), scale=st.one_of(st.none(), st.sampled_from([0.001, 0.01])))
def test_rigid_pose_hits_target_and_aligns(kp, task, scale):
    t, r = task
    sol = solve_pose(kp, t, r, force_scale=scale)
    g, f, e = apply_pose(kp, sol)
    assert np.linalg.norm(f - t[:2]) < 1e-9
    np.testing.assert_allclose(sol.function_xy, f, atol=1e-12)
    assert sol.residual < 1e-9
    assert angle_between(e - f, r[:2] - t[:2]) < 1e-7
    assert sol.misalignment < 1e-7
    # the yaw bookkeeping: the gripper turns with the tool
    assert sol.yaw == pytest.approx(kp.grasp_yaw + sol.turn, abs=1e-12)
    assert -math.pi <= sol.turn <= math.pi


# -- (c) constraints ----------------------------------------------------------------------------

@st.composite
def constrained_cases(draw):
    kp, (t, r) = draw(tools()), draw(tasks())
    scale = draw(st.sampled_from([None, None, 0.05]))
    g0 = solve_pose(kp, t, r, force_scale=scale).grasp_xy
    workspace = None
    if draw(st.booleans()):
        # a box around the unconstrained grasp point that often cuts it off
        cx, cy = g0 + np.array([draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.3, 0.3))])
        hx, hy = draw(st.floats(0.02, 0.4)), draw(st.floats(0.02, 0.4))
        workspace = Workspace(cx - hx, cx + hx, cy - hy, cy + hy)
    n_obs = draw(st.integers(0 if workspace is not None else 1, 3))
    obstacles = []
    for _ in range(n_obs):
        rho, phi = draw(st.floats(0.01, 0.2)), draw(angle)
        obstacles.append(np.array([g0[0] + rho * math.cos(phi), g0[1] + rho * math.sin(phi), 0.0]))
    # two stand-offs from (nearly) opposite sides give (nearly) anti-parallel half-planes whose
    # wedge-shaped intersection lies ~gap/sin(angle) away (metres to kilometres): the oracle's
    # interior-point solvers fail there, so keep them > ~18 degrees from anti-parallel
    units = [(o[:2] - g0) / np.linalg.norm(o[:2] - g0) for o in obstacles]
    assume(all(u @ v > -0.95 for i, u in enumerate(units) for v in units[i + 1:]))
    standoff = draw(st.floats(0.0, 0.2))
    return kp, t, r, workspace, obstacles, standoff, scale


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=constrained_cases())
def test_constrained_matches_cvxpy(case):
    kp, t, r, workspace, obstacles, standoff, scale = case
    H, eps = oracle_rows(kp, t, r, workspace, obstacles, standoff, scale)
    Hk, epsk, names = build_constraints(kp, t, r, workspace=workspace, obstacles=obstacles, standoff=standoff,
                                        force_scale=scale)
    np.testing.assert_allclose(Hk, H, atol=1e-12)
    np.testing.assert_allclose(epsk, eps, atol=1e-12)
    assert len(names) == len(H)
    Q, b = oracle_qp(kp, t, r, scale)
    status, z = cvxpy_solve(Q, b, H, eps)
    sol = solve_pose(kp, t, r, workspace=workspace, obstacles=obstacles, standoff=standoff, force_scale=scale)
    standoff_active = any("standoff" in a for a in sol.active)
    event(f"{sol.status}, {len(sol.active)} active" + (", stand-off" if standoff_active else ""))
    # a constraint passing (almost) exactly through the unconstrained optimum is degenerate: the
    # oracle's interior point method then only converges to ~1e-5
    z0 = -0.5 * np.linalg.solve(Q, b)
    degenerate = len(H) > 0 and np.min(np.abs(H @ z0 - eps)) < 1e-6
    if status == cp.INFEASIBLE:
        assert sol.status == "infeasible"
        with pytest.raises(PoseInfeasibleError):
            keypoints_to_pose_constrained(kp, t, r, workspace=workspace, obstacles=obstacles, standoff=standoff,
                                          force_scale=scale)
        return
    assert status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and sol.status == "optimal"
    tol = 1e-4 if degenerate or status == cp.OPTIMAL_INACCURATE else 1e-6
    np.testing.assert_allclose(sol.z, z, atol=tol)
    assert np.all(H @ sol.z >= eps - 1e-9)
    slack = H @ sol.z - eps
    assert set(sol.active) == {names[i] for i in np.flatnonzero(slack <= 1e-9)}
    # the rigid grasp point honours the real constraints, including the true (disc) stand-off
    grasp = sol.grasp_xy
    if workspace is not None:
        assert workspace.x_min - 1e-9 <= grasp[0] <= workspace.x_max + 1e-9
        assert workspace.y_min - 1e-9 <= grasp[1] <= workspace.y_max + 1e-9
    for o in obstacles:
        assert np.linalg.norm(grasp - o[:2]) >= standoff - 1e-9
    # consistent rigid pose: the reported function point and residual are those of the moved tool
    g, f, e = apply_pose(kp, sol)
    np.testing.assert_allclose(f, sol.function_xy, atol=1e-12)
    assert sol.residual == pytest.approx(np.linalg.norm(f - t[:2]), abs=1e-12)
    assert sol.misalignment == pytest.approx(angle_between(e - f, r[:2] - t[:2]), abs=1e-9)
    if not sol.active:
        assert sol.residual < 1e-9 and sol.misalignment < 1e-7
    # the Clarabel path solves the same 4-D QP (to an interior-point method's accuracy)
    alt = solve_pose(kp, t, r, workspace=workspace, obstacles=obstacles, standoff=standoff, force_scale=scale,
                     method="clarabel")
    assert alt.status == "optimal"
    np.testing.assert_allclose(alt.z, sol.z, atol=1e-4 if degenerate else 1e-5)


# -- (d, e) rigidity and invariance -------------------------------------------------------------

@SETTINGS
@given(kp=tools(), task=tasks(), constrained=st.booleans())
def test_recovered_pose_is_a_rigid_transform(kp, task, constrained):
    t, r = task
    kw = dict(workspace=DEFAULT_WORKSPACE, obstacles=[t], standoff=0.05) if constrained else {}
    sol = solve_pose(kp, t, r, **kw)
    before = np.array([np.asarray(v, float)[:2] for v in (kp.grasp, kp.function, kp.effect)])
    after = apply_pose(kp, sol)
    np.testing.assert_allclose(after[0], sol.grasp_xy, atol=1e-15)
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        assert np.linalg.norm(after[i] - after[j]) == pytest.approx(np.linalg.norm(before[i] - before[j]), abs=1e-12)
    # the tool's intrinsic angle gamma is unchanged by the move
    L, gamma = tool_geometry(kp)
    assert angle_between(after[0] - after[1], rot(gamma).T @ (after[2] - after[1])) < 1e-9


@SETTINGS
@given(kp=tools(), task=tasks(), shift=st.tuples(st.floats(-2, 2), st.floats(-2, 2)))
def test_translation_invariance(kp, task, shift):
    t, r = task
    v = np.array([shift[0], shift[1], 0.0])
    moved = Keypoints(kp.grasp + v, kp.grasp_yaw, kp.function + v, kp.effect + v)
    a, b = solve_pose(kp, t, r), solve_pose(moved, t + v, r + v)
    np.testing.assert_allclose(b.grasp_xy, a.grasp_xy + v[:2], atol=1e-9)
    np.testing.assert_allclose(b.z, a.z + np.tile(v[:2], 2), atol=1e-9)
    assert math.remainder(b.yaw - a.yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


# -- plain examples with hand-checked numbers ---------------------------------------------------

def stick(yaw=0.3) -> Keypoints:
    """A straight tool along +x: grasp (0.4, 0), function (0.6, 0), effect further along +x."""
    return Keypoints(np.array([0.4, 0.0, 0.02]), yaw, np.array([0.6, 0.0, 0.02]), np.array([0.7, 0.0, 0.02]))


def hammer() -> Keypoints:
    """Handle along +x, head at the end, striking face towards +y."""
    return Keypoints(np.array([0.5, -0.2, 0.02]), 0.0, np.array([0.7, -0.2, 0.02]), np.array([0.7, -0.1, 0.02]))


def test_stick_push_plus_x():
    t, r = np.array([0.7, 0.1, 0.0]), np.array([0.8, 0.1, 0.0])
    L, gamma = tool_geometry(stick())
    assert L == pytest.approx(0.2) and abs(gamma) == pytest.approx(math.pi)
    Q, b = build_qp(stick(), t, r)
    # s = 2L = 0.4, w_hat = R(-pi)(1, 0) = (-1, 0): b = [0.4, 0, -1.4 - 0.4, -0.2]
    np.testing.assert_allclose(b, [0.4, 0.0, -1.8, -0.2], atol=1e-12)
    sol = solve_pose(stick(), t, r)
    np.testing.assert_allclose(sol.z, [0.5, 0.1, 0.7, 0.1], atol=1e-12)
    np.testing.assert_allclose(sol.grasp_xy, [0.5, 0.1], atol=1e-12)
    assert sol.turn == pytest.approx(0.0, abs=1e-12) and sol.yaw == pytest.approx(0.3)
    assert sol.solver == "closed-form"
    # the authors' scale only shortens the auxiliary vector: z = [t + (s/2) w_hat; t]
    np.testing.assert_allclose(solve_pose(stick(), t, r, force_scale=0.01).z, [0.695, 0.1, 0.7, 0.1], atol=1e-12)
    np.testing.assert_allclose(solve_pose(stick(), t, r, force_scale=0.01).grasp_xy, [0.5, 0.1], atol=1e-12)


def test_stick_push_plus_y_turns_a_quarter():
    t, r = np.array([0.7, 0.1, 0.0]), np.array([0.7, 0.3, 0.0])
    sol = solve_pose(stick(), t, r)
    np.testing.assert_allclose(sol.grasp_xy, [0.7, -0.1], atol=1e-12)
    assert sol.turn == pytest.approx(math.pi / 2) and sol.yaw == pytest.approx(0.3 + math.pi / 2)


def test_hammer_with_binding_workspace():
    t, r = np.array([0.74, 0.1, 0.0]), np.array([0.84, 0.1, 0.0])
    free = solve_pose(hammer(), t, r)
    np.testing.assert_allclose(free.grasp_xy, [0.74, 0.3], atol=1e-12)
    assert free.turn == pytest.approx(-math.pi / 2)
    # y <= 0.25 cuts the grasp point off by 5 cm along the tool: z splits the shift (k = 1),
    # the heading is unchanged and the rigid function point ends 5 cm short of the target
    sol = solve_pose(hammer(), t, r, workspace=Workspace(y_max=0.25))
    np.testing.assert_allclose(sol.z, [0.74, 0.25, 0.74, 0.075], atol=1e-12)
    np.testing.assert_allclose(sol.grasp_xy, [0.74, 0.25], atol=1e-12)
    np.testing.assert_allclose(sol.function_xy, [0.74, 0.05], atol=1e-12)
    assert sol.active == ("y_max",) and sol.residual == pytest.approx(0.05) and sol.misalignment < 1e-12
    xy, yaw = keypoints_to_pose_constrained(hammer(), t, r, workspace=Workspace(y_max=0.25))
    np.testing.assert_allclose(xy, [0.74, 0.25], atol=1e-12)


def test_corner_of_the_box_and_standoff_against_cvxpy():
    t, r = np.array([0.74, 0.1, 0.0]), np.array([0.84, 0.2, 0.0])     # force at 45 degrees
    # unconstrained grasp point t + 0.2 (-c, c) = (0.599, 0.241); the box corner (0.62, 0.22) cuts it off
    ws, obs = Workspace(x_min=0.62, y_max=0.22), [np.array([0.7, 0.3, 0.0])]
    for kw in (dict(workspace=ws), dict(workspace=ws, obstacles=obs, standoff=0.12)):
        sol = solve_pose(hammer(), t, r, **kw)
        H, eps, names = build_constraints(hammer(), t, r, **kw)
        Q, b = build_qp(hammer(), t, r)
        status, z = cvxpy_solve(Q, b, H, eps)
        np.testing.assert_allclose(sol.z, z, atol=1e-7)
        assert len(sol.active) >= 1 and sol.status == "optimal"
    corner = solve_pose(hammer(), t, r, workspace=ws)
    assert set(corner.active) == {"x_min", "y_max"}
    np.testing.assert_allclose(corner.grasp_xy, [0.62, 0.22], atol=1e-12)
    both = solve_pose(hammer(), t, r, workspace=ws, obstacles=obs, standoff=0.12)
    assert "standoff[0]" in both.active and np.linalg.norm(both.grasp_xy - obs[0][:2]) >= 0.12 - 1e-12


def test_infeasible_constraints():
    t, r = np.array([0.74, 0.1, 0.0]), np.array([0.84, 0.1, 0.0])
    kw = dict(workspace=Workspace(0.3, 0.75, -0.4, 0.4), obstacles=[np.array([0.6, 0.0]), np.array([0.5, 0.3])],
              standoff=0.6)
    sol = solve_pose(hammer(), t, r, **kw)
    assert sol.status == "infeasible" and sol.active
    assert solve_pose(hammer(), t, r, method="clarabel", **kw).status == "infeasible"
    with pytest.raises(PoseInfeasibleError):
        keypoints_to_pose_constrained(hammer(), t, r, **kw)


def test_the_authors_nonnegativity_bound_distorts_an_axis_target():
    """t_y = 0 and w_hat at -45 degrees: with z >= 0 (the authors' H = I, eps = 0) the heading comes
    out at atan2(-1/4, 1/2) instead of -45 degrees; without it the pose is exact."""
    c = math.sqrt(0.5)
    # function->grasp along +x, effect at -45 degrees from it: gamma = -45 deg, w_hat = R(45 deg)(0, -1)
    kp = Keypoints(np.array([0.0, 0.0, 0.0]), 0.0, np.array([-0.2, 0.0, 0.0]),
                   np.array([-0.2 + 0.1 * c, -0.1 * c, 0.0]))
    t, r = np.array([0.8, 0.0, 0.0]), np.array([0.8, -0.1, 0.0])
    Q, b = build_qp(kp, t, r, force_scale=0.01)
    _, z = cvxpy_solve(Q, b, np.eye(4), np.zeros(4))
    d = z[:2] - z[2:]
    assert math.degrees(math.atan2(d[1], d[0])) == pytest.approx(math.degrees(math.atan2(-0.25, 0.5)), abs=1e-4)
    assert z[3] == pytest.approx(0.01 * c / 4, abs=1e-7)          # the function point pushed off the target
    sol = solve_pose(kp, t, r, force_scale=0.01)
    dd = sol.z[:2] - sol.z[2:]
    assert math.degrees(math.atan2(dd[1], dd[0])) == pytest.approx(-45.0)
    assert sol.residual < 1e-12 and sol.misalignment < 1e-12


def test_degenerate_inputs_rejected():
    t, r = np.array([0.7, 0.1, 0.0]), np.array([0.8, 0.1, 0.0])
    g = np.array([0.5, 0.0, 0.0])
    with pytest.raises(ValueError):
        solve_pose(Keypoints(g, 0.0, g.copy(), g + 0.1), t, r)
    with pytest.raises(ValueError):
        solve_pose(stick(), t, t)
    with pytest.raises(ValueError):
        solve_pose(stick(), t, r, force_scale=0.0)
    with pytest.raises(ValueError):
        solve_pose(stick(), t, r, method="osqp")


def test_solvers_print_nothing(capfd):
    t, r = np.array([0.74, 0.1, 0.0]), np.array([0.84, 0.2, 0.0])
    kw = dict(workspace=Workspace(x_min=0.62, y_max=0.22), obstacles=[np.array([0.7, 0.3, 0.0])], standoff=0.12)
    a = solve_pose(hammer(), t, r, **kw)
    b = solve_pose(hammer(), t, r, method="clarabel", **kw)
    assert a.solver == "active-set" and b.solver == "clarabel"
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_keypoints_to_pose_is_the_unconstrained_solution():
    kp = Keypoints(np.array([0.4, -0.2, 0.02]), 0.3, np.array([0.55, -0.1, 0.02]), np.array([0.58, -0.06, 0.02]))
    target, receiver = np.array([0.74, 0.1, 0.02]), np.array([0.84, 0.1, 0.02])
    xy, yaw = keypoints_to_pose(kp, target, receiver)
    sol = solve_pose(kp, target, receiver)
    np.testing.assert_allclose(xy, sol.grasp_xy)
    assert yaw == sol.yaw
    assert sol.residual < 1e-9 and sol.misalignment < 1e-7
