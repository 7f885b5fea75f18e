"""The KETO action optimisation (paper Sec. IV-B): tool keypoints -> the tool's final planar pose.

Everything here is planar: only the x, y of the keypoints, the target and the receiver are used,
and the tool turns about the vertical axis through the grasp point.

Notation
--------
Tool keypoints before the motion (xy): grasp point g, function point f, effect point e.

    a = g - f               function -> grasp vector, L = |a| (the tool's grasp-function distance)
    e_vec = e - f           the tool's effect direction (function -> effect)
    gamma                   the signed angle from a to e_vec (counter-clockwise positive), so
                            e_vec / |e_vec| = R(gamma) a / L, with R(.) the planar rotation matrix.

L and gamma are properties of the rigid tool: they do not change when the tool moves.
The task gives the target point t and the receiver point r; the wanted force direction is
F = (r - t) / |r - t| = (alpha, beta).

The decision variable is z = [x_g, y_g, x_f, y_f] = [p_g; p_f], the final positions of the grasp
and function points.

Derivation of the quadratic cost
--------------------------------
Two goals.

(1) The function point on the target: minimise |p_f - t|^2.

(2) The effect direction along the force. After the motion the effect direction is
    R(gamma) (p_g - p_f) / |p_g - p_f|, so the alignment to maximise is

        F . R(gamma) (p_g - p_f) / |p_g - p_f|  =  (R(-gamma) F) . (p_g - p_f) / |p_g - p_f|
                                                =  v^T z / |p_g - p_f|

    with   w_hat = R(-gamma) F = ( alpha cos(gamma) + beta sin(gamma),
                                  -alpha sin(gamma) + beta cos(gamma) )
    and    v = [w_hat; -w_hat]   (v^T z = w_hat . (p_g - p_f)).

    w_hat is the direction the final function->grasp vector must have for the effect to point
    along F. The division by the norm makes the problem non-convex; as in the paper it is
    replaced by a reward minus a quadratic penalty,  s v^T z - |p_g - p_f|^2,  where s > 0 is the
    scale of the force term (``force_scale``).

The cost to minimise is therefore

    J(z) = |p_f - t|^2 + |p_g - p_f|^2 - s w_hat . (p_g - p_f)
         = z^T Q z + b^T z + |t|^2

with (expanding |p_g - p_f|^2 + |p_f|^2 = |p_g|^2 - 2 p_g.p_f + 2|p_f|^2, I the 2x2 identity)

    Q = [[ I, -I],          b = [ -s w_hat        ]  = -s v + [0; -2t],
         [-I, 2I]]               [  s w_hat - 2 t ]

    b = [ -s(alpha cos(gamma) + beta sin(gamma)),
          -s(-alpha sin(gamma) + beta cos(gamma)),
          -2 t_x + s(alpha cos(gamma) + beta sin(gamma)),
          -2 t_y + s(-alpha sin(gamma) + beta cos(gamma)) ].

Q is positive definite (eigenvalues (3 -+ sqrt 5)/2 = 0.38, 2.62, each twice), so the QP has a
unique minimiser. Completing the square,

    J(z) = |p_f - t|^2 + |(p_g - p_f) - (s/2) w_hat|^2 - s^2/4,

and with Q^-1 = [[2I, I], [I, I]] the unconstrained optimum z* = -1/2 Q^-1 b is

    p_f* = t,        p_g* = t + (s/2) w_hat.

About the paper's printed v: its second entry reads -beta sin(gamma) + beta cos(gamma) and its
fourth beta sin(gamma) - beta cos(gamma); from the rotation above they must be
-alpha sin(gamma) + beta cos(gamma) and alpha sin(gamma) - beta cos(gamma) (alpha, not beta,
multiplies sin(gamma)). The printed b carries the same slip. The paper also leaves
(alpha, beta) = x_r - x_t unnormalised, so its length silently plays the role of s; here F is a
unit vector and s is explicit.

The force scale s
-----------------
Without constraints s only sets |p_g* - p_f*| = s/2; the heading of p_g* - p_f* (w_hat), and so
the recovered pose, do not depend on it. The default s = 2L ("tool-matched") makes
|p_g* - p_f*| = L, i.e. the QP's z is itself the rigid placement of the tool: the second term of J
becomes |(p_g - p_f) - L w_hat|^2, the squared distance of the final function->grasp vector from
the rigid, aligned one. With constraints, s is the trade-off between the two goals (see below):
small s turns the tool about the target to satisfy a constraint (function point stays on the
target, the effect direction gives way), large s shifts the tool (alignment kept, the function
point gives way). The authors used s = 0.01 (hammer, reach) and s = 0.001 (push, pull).

Recovering the rigid pose
-------------------------
From z the heading of the final function->grasp vector is u = (p_g - p_f) / |p_g - p_f|. The
turn of the tool (about the vertical axis) is the change of the grasp->function heading,
turn = atan2(-u) - atan2(f - g), wrapped to [-pi, pi]; the gripper's final yaw is
grasp_yaw + turn. Without active constraints the grasp point's final position is

    x_T = t + L u,

so the rigid tool puts its function point exactly on t (x_T - L u = t) and, since u = w_hat,
its effect direction R(gamma) u = F exactly along the force.

Constraints  H z >= eps
-----------------------
The constraints are written on the final position of the real (rigid) grasp point. The QP's
grasp variable p_g is that point only when s = 2L, so the constraints act on the linear map

    x_T(z) = p_f + k (p_g - p_f),     k = 2L / s        (= p_g for the default s),

which equals t + L w_hat = x_T at the unconstrained optimum for every s. Every constraint is a
half-plane  a . x_T(z) >= c  with |a| = 1, i.e. a row  H_i = [k a, (1 - k) a],  eps_i = c:

* workspace box (``Workspace``): x_min <= x_T,x <= x_max, y_min <= x_T,y <= y_max. The defaults
  (x in [0.30, 0.75], |y| <= 0.40) keep the grasp point in front of a Panda whose base is at the
  world origin, inside its comfortable top-down reach;
* stand-off: |x_T - o| >= r for every obstacle point o (e.g. the target objects). The disc
  constraint is not convex, so it is linearised as the half-plane through the point at distance
  r from o along n = (x_T0 - o)/|x_T0 - o|, with x_T0 = t + L w_hat the unconstrained grasp
  point: n . x_T >= n . o + r. The half-plane lies inside the allowed region, so satisfying it
  guarantees the true stand-off. (If x_T0 == o the direction w_hat is used for n.)

When a constraint binds, the pose is still rigid: u (from the constrained z) gives the heading
and the turn, the grasp point is x_T = x_T(z), which satisfies every constraint exactly, and the
function point ends at x_T - L u, off the target by ``residual``; ``misalignment`` is the angle
between the final effect direction R(gamma) u and F.

Solver
------
Substituting d = p_g - p_f, J = |p_f - t|^2 + |d - (s/2) w_hat|^2 + const and x_T(z) = p_f + k d.
For a fixed x_T = x_T0 + delta the cost is minimised by p_f = t + delta/(1+k^2),
d = (s/2) w_hat + k delta/(1+k^2), with the value |delta|^2/(1+k^2). So the constrained 4-D QP is
exactly the Euclidean projection of x_T0 onto the polygon {x : a_i . x >= c_i}. That projection
is solved exactly in plain Python: if x_T0 is feasible it is the closed form; otherwise the
solution is the nearest feasible point among the projections onto the lines of violated
constraints and the intersections of a violated constraint's line with any other line (at the
optimum at least one constraint violated at x_T0 is active, and at most two independent ones
are needed in 2-D); the first candidate that is feasible and has non-negative multipliers is a
KKT point, hence the optimum. A projection more than MAX_SHIFT = 100 m away is reported
infeasible.
``method="clarabel"`` instead solves the 4-D QP (P = 2Q, q = b, H z >= eps)
with Clarabel, silently; the tests check both against cvxpy.

Reconciliation with the authors' code
-------------------------------------
The authors' QP (Q = [[I, -I], [-I, 2I]], b = [-w; w - 2t], w = R(-theta) f, f = s f_hat) is
this one: their theta is gamma (angle of the effect vector minus that of the function->grasp
vector) and their w is s w_hat. Their p_1 is the auxiliary point t + w/2, 0.5 s (5 mm or 0.5 mm)
from the function point, and their decoding g* = t + d R(-theta) f_hat is x_T = t + L u above.
What differs is their constraint x >= 0 on all four entries of z (H = I, eps = 0), which is
dropped here: world coordinates are not a workspace (half of the Panda's workspace has y < 0)
and the bound distorts the answer as soon as it binds. Take a target on an axis, t = (0.8, 0),
and w_hat = (cos(-45 deg), sin(-45 deg)) (e.g. a pull with force -y and gamma = -45 deg): then
p_g,y* = -s/(2 sqrt 2) < 0 is cut off. With y_g = 0 fixed the y-part of the cost,
(0 - y_f - w_y/2)^2 + y_f^2, is minimised at y_f = -w_y/4, so d_y = w_y/4 while d_x = w_x/2:
the heading becomes atan2(-1/4, 1/2) = -26.6 deg instead of -45 deg, the effect direction is
18.4 deg off the force, and the function point sits s/(4 sqrt 2) off the target. The same happens
with t_x = 0 and w_x < 0, and a target with a negative coordinate cannot be reached at all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from keto.keypoints import Keypoints

__all__ = [
    "DEFAULT_WORKSPACE",
    "PoseInfeasibleError",
    "PoseSolution",
    "Workspace",
    "build_constraints",
    "build_qp",
    "keypoints_to_pose",
    "keypoints_to_pose_constrained",
    "solve_pose",
    "tool_geometry",
]

#: degenerate-geometry threshold (m): grasp-function distance, effect length, |x_r - x_t|
MIN_LENGTH = 1e-9
#: feasibility tolerance of a half-plane constraint (m)
FEAS_TOL = 1e-10
#: a constraint counts as active when its slack is below this (m)
ACTIVE_TOL = 1e-9
#: a projection further than this from the unconstrained grasp point counts as infeasible (m); it
#: only arises from nearly anti-parallel stand-off half-planes, whose wedge-shaped intersection
#: reaches the allowed side ~gap/sin(angle) away
MAX_SHIFT = 100.0
#: default stand-off of the final grasp point from obstacle points (m)
DEFAULT_STANDOFF = 0.05

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class Workspace:
    """Axis-aligned box (m, world frame) for the final grasp point."""

    x_min: float = 0.30
    x_max: float = 0.75
    y_min: float = -0.40
    y_max: float = 0.40

    def __post_init__(self) -> None:
        if not (self.x_min <= self.x_max and self.y_min <= self.y_max):
            raise ValueError(f"empty workspace box {self}")


DEFAULT_WORKSPACE = Workspace()


@dataclass(frozen=True, slots=True)
class PoseSolution:
    """Result of :func:`solve_pose`.

    grasp_xy: x_T, the final xy of the grasp point. yaw: the gripper's final yaw (grasp_yaw + turn).
    turn: rotation of the tool about the vertical axis (rad, in [-pi, pi]). z: the QP solution
    [x_g, y_g, x_f, y_f]. function_xy: where the rigid tool's function point ends up; residual:
    its distance to the target. misalignment: angle (rad) between the final effect direction and
    the force direction. active: names of the binding constraints ("x_min", "x_max", "y_min",
    "y_max", "standoff[i]"). status: "optimal" or "infeasible" (then the pose is the
    unconstrained one and ``active`` lists the violated constraints); the Clarabel path may also
    report "clarabel: <its status>" when it does not converge. solver: "closed-form",
    "active-set" or "clarabel".
    """

    grasp_xy: np.ndarray
    yaw: float
    turn: float
    z: np.ndarray
    function_xy: np.ndarray
    residual: float
    misalignment: float
    active: tuple[str, ...]
    status: str
    solver: str


class PoseInfeasibleError(ValueError):
    """The constraints leave no admissible final grasp point."""


# -- geometry -----------------------------------------------------------------------------------

def _xy(v) -> tuple[float, float]:
    return float(v[0]), float(v[1])


class _Problem(NamedTuple):
    """The scalars of one problem (a NamedTuple: cheap to build on the fast path)."""

    tx: float
    ty: float
    length: float        # L
    cos_g: float         # cos(gamma)
    sin_g: float         # sin(gamma)
    fx: float            # unit force direction F
    fy: float
    wx: float            # w_hat = R(-gamma) F
    wy: float
    scale: float         # s
    psi0: float          # initial grasp->function heading


def _problem(kp: Keypoints, target, receiver, force_scale: float | None) -> _Problem:
    gx, gy = _xy(kp.grasp)
    fx, fy = _xy(kp.function)
    ex, ey = _xy(kp.effect)
    tx, ty = _xy(target)
    rx, ry = _xy(receiver)
    ax, ay = gx - fx, gy - fy
    length = math.hypot(ax, ay)
    ux, uy = ex - fx, ey - fy
    elen = math.hypot(ux, uy)
    Fx, Fy = rx - tx, ry - ty
    flen = math.hypot(Fx, Fy)
    if length < MIN_LENGTH or elen < MIN_LENGTH or flen < MIN_LENGTH:
        raise ValueError(f"degenerate keypoints: grasp-function {length:.3g} m, effect {elen:.3g} m, "
                         f"receiver-target {flen:.3g} m")
    norm = length * elen
    cos_g = (ax * ux + ay * uy) / norm
    sin_g = (ax * uy - ay * ux) / norm
    Fx, Fy = Fx / flen, Fy / flen
    wx = Fx * cos_g + Fy * sin_g
    wy = -Fx * sin_g + Fy * cos_g
    scale = 2.0 * length if force_scale is None else float(force_scale)
    if not scale > 0.0:
        raise ValueError(f"force_scale must be positive, got {force_scale}")
    return _Problem(tx, ty, length, cos_g, sin_g, Fx, Fy, wx, wy, scale, math.atan2(-ay, -ax))


def tool_geometry(kp: Keypoints) -> tuple[float, float]:
    """(L, gamma): the grasp-function distance and the signed angle from (grasp - function) to
    (effect - function), both xy only."""
    gx, gy = _xy(kp.grasp)
    fx, fy = _xy(kp.function)
    ex, ey = _xy(kp.effect)
    ax, ay, ux, uy = gx - fx, gy - fy, ex - fx, ey - fy
    return math.hypot(ax, ay), math.atan2(ax * uy - ay * ux, ax * ux + ay * uy)


def build_qp(kp: Keypoints, target, receiver, *, force_scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(Q (4, 4), b (4,)) of the cost z^T Q z + b^T z (see the module docstring)."""
    pr = _problem(kp, target, receiver, force_scale)
    return _qp_arrays(pr)


def _qp_arrays(pr: _Problem) -> tuple[np.ndarray, np.ndarray]:
    eye = np.eye(2)
    Q = np.block([[eye, -eye], [-eye, 2.0 * eye]])
    sw = pr.scale * np.array([pr.wx, pr.wy])
    b = np.concatenate([-sw, sw - 2.0 * np.array([pr.tx, pr.ty])])
    return Q, b


# -- constraints --------------------------------------------------------------------------------

def _rows(pr: _Problem, workspace: Workspace | None, obstacles, standoff: float
          ) -> tuple[list[tuple[float, float, float]], list[str]]:
    """Half-planes a . x_T >= c (|a| = 1) on the final grasp point, with their names."""
    rows: list[tuple[float, float, float]] = []
    names: list[str] = []
    if workspace is not None:
        rows += [(1.0, 0.0, workspace.x_min), (-1.0, 0.0, -workspace.x_max),
                 (0.0, 1.0, workspace.y_min), (0.0, -1.0, -workspace.y_max)]
        names += ["x_min", "x_max", "y_min", "y_max"]
    if obstacles is not None and len(obstacles):
        if standoff < 0.0:
            raise ValueError(f"standoff must be >= 0, got {standoff}")
        g0x = pr.tx + pr.length * pr.wx
        g0y = pr.ty + pr.length * pr.wy
        for i, o in enumerate(obstacles):
            ox, oy = _xy(o)
            nx, ny = g0x - ox, g0y - oy
            n = math.hypot(nx, ny)
            if n < MIN_LENGTH:
                nx, ny = pr.wx, pr.wy
            else:
                nx, ny = nx / n, ny / n
            rows.append((nx, ny, nx * ox + ny * oy + standoff))
            names.append(f"standoff[{i}]")
    return rows, names


def build_constraints(kp: Keypoints, target, receiver, *, workspace: Workspace | None = None,
                      obstacles: Sequence | np.ndarray = (), standoff: float = DEFAULT_STANDOFF,
                      force_scale: float | None = None) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """(H (m, 4), eps (m,), names): the constraints H z >= eps of :func:`solve_pose`."""
    pr = _problem(kp, target, receiver, force_scale)
    rows, names = _rows(pr, workspace, obstacles, standoff)
    H, eps = _constraint_arrays(pr, rows)
    return H, eps, tuple(names)


def _constraint_arrays(pr: _Problem, rows) -> tuple[np.ndarray, np.ndarray]:
    k = 2.0 * pr.length / pr.scale
    if not rows:
        return np.zeros((0, 4)), np.zeros(0)
    a = np.array([(r[0], r[1]) for r in rows])
    return np.hstack([k * a, (1.0 - k) * a]), np.array([r[2] for r in rows])


# -- solving ------------------------------------------------------------------------------------

def _feasible(px: float, py: float, rows) -> bool:
    for ax, ay, c in rows:
        if ax * px + ay * py < c - FEAS_TOL:
            return False
    return True


def _project(g0x: float, g0y: float, rows, slack) -> tuple[float, float] | None:
    """Euclidean projection of (g0x, g0y) onto {x : a_i . x >= c_i}; None if that set is empty
    (or the projection is further than MAX_SHIFT).

    ``slack[i]`` = a_i . g0 - c_i; assumes at least one row is violated. Candidates are the
    projections onto the lines of violated rows and the intersections of a violated row's line
    with another line. A feasible candidate whose multipliers are non-negative is a KKT point of
    this convex problem, hence the projection, and is returned at once; the fallback (never
    needed in exact arithmetic) is the nearest feasible candidate."""
    m = len(rows)
    violated = [i for i in range(m) if slack[i] < -FEAS_TOL]
    singles = []
    for i in violated:
        ax, ay, _ = rows[i]
        v = -slack[i]
        px, py = g0x + v * ax, g0y + v * ay
        if _feasible(px, py, rows):
            return (px, py) if v <= MAX_SHIFT else None
        singles.append((v * v, px, py))
    vertices = []
    for i in violated:
        ai, bi, ci = rows[i]
        for j in range(m):
            if j == i or (j < i and slack[j] < -FEAS_TOL):
                continue        # the pair (j, i) was already tried
            aj, bj, cj = rows[j]
            det = ai * bj - bi * aj
            if abs(det) < 1e-12:
                continue        # parallel lines
            px = (ci * bj - bi * cj) / det
            py = (ai * cj - ci * aj) / det
            dx, dy = px - g0x, py - g0y
            d2 = dx * dx + dy * dy
            # p - g0 = mu_i a_i + mu_j a_j; the optimum needs mu >= 0
            mu_i = (dx * bj - dy * aj) / det
            mu_j = (ai * dy - bi * dx) / det
            if mu_i >= -FEAS_TOL and mu_j >= -FEAS_TOL and _feasible(px, py, rows):
                return (px, py) if d2 <= MAX_SHIFT * MAX_SHIFT else None
            vertices.append((d2, px, py))
    for d2, px, py in sorted(singles + vertices):
        if d2 > MAX_SHIFT * MAX_SHIFT:
            return None
        if _feasible(px, py, rows):
            return px, py
    return None


def _finish(pr: _Problem, z: tuple[float, float, float, float], grasp_yaw: float, active: tuple[str, ...],
            status: str, solver: str, constrained: bool) -> PoseSolution:
    pgx, pgy, pfx, pfy = z
    dx, dy = pgx - pfx, pgy - pfy
    dn = math.hypot(dx, dy)
    if dn < MIN_LENGTH * pr.scale:
        ux, uy = pr.wx, pr.wy      # the constraint collapsed p_g onto p_f: keep the aligned heading
    else:
        ux, uy = dx / dn, dy / dn
    L = pr.length
    if constrained:
        k = 2.0 * L / pr.scale
        gx, gy = pfx + k * dx, pfy + k * dy
    else:
        gx, gy = pr.tx + L * ux, pr.ty + L * uy
    fx, fy = gx - L * ux, gy - L * uy
    turn = math.remainder(math.atan2(-uy, -ux) - pr.psi0, _TWO_PI)
    # final effect direction R(gamma) u against the force direction
    evx = pr.cos_g * ux - pr.sin_g * uy
    evy = pr.sin_g * ux + pr.cos_g * uy
    mis = abs(math.atan2(evx * pr.fy - evy * pr.fx, evx * pr.fx + evy * pr.fy))
    return PoseSolution(np.array((gx, gy)), grasp_yaw + turn, turn, np.array(z), np.array((fx, fy)),
                        math.hypot(fx - pr.tx, fy - pr.ty), mis, active, status, solver)


def solve_pose(kp: Keypoints, target, receiver, *, workspace: Workspace | None = None,
               obstacles: Sequence | np.ndarray = (), standoff: float = DEFAULT_STANDOFF,
               force_scale: float | None = None, method: str = "active-set") -> PoseSolution:
    """Solve the keypoint QP and recover the rigid final pose of the tool.

    kp: tool keypoints (world frame, only xy used). target, receiver: x_t and x_r (xy or xyz);
    the force direction is x_r - x_t. workspace: box for the final grasp point (None: no box).
    obstacles: points (xy or xyz) the final grasp point must stay ``standoff`` metres away from
    (linearised, see the module docstring). force_scale: s, the scale of the alignment term
    (None: 2 L, the tool-matched scale). method: "active-set" (exact, numpy-free fast path) or
    "clarabel" (the 4-D QP through Clarabel, for cross-checking).
    """
    pr = _problem(kp, target, receiver, force_scale)
    grasp_yaw = float(kp.grasp_yaw)
    rows, names = _rows(pr, workspace, obstacles, standoff)
    if method == "clarabel":
        return _solve_clarabel(pr, rows, names, grasp_yaw)
    if method != "active-set":
        raise ValueError(f"unknown method {method!r} (expected 'active-set' or 'clarabel')")
    half = 0.5 * pr.scale
    z0 = (pr.tx + half * pr.wx, pr.ty + half * pr.wy, pr.tx, pr.ty)
    g0x = pr.tx + pr.length * pr.wx
    g0y = pr.ty + pr.length * pr.wy
    slack = [ax * g0x + ay * g0y - c for ax, ay, c in rows]
    violated = tuple(names[i] for i, sl in enumerate(slack) if sl < -FEAS_TOL)
    if not violated:
        # constraints whose boundary passes through the optimum are reported (with zero multiplier)
        touching = tuple(names[i] for i, sl in enumerate(slack) if sl <= ACTIVE_TOL)
        return _finish(pr, z0, grasp_yaw, touching, "optimal", "closed-form", False)
    proj = _project(g0x, g0y, rows, slack)
    if proj is None:
        return _finish(pr, z0, grasp_yaw, violated, "infeasible", "active-set", False)
    gx, gy = proj
    k = 2.0 * pr.length / pr.scale
    sh = 1.0 / (1.0 + k * k)
    ddx, ddy = (gx - g0x) * sh, (gy - g0y) * sh
    pfx, pfy = pr.tx + ddx, pr.ty + ddy
    z = (pfx + half * pr.wx + k * ddx, pfy + half * pr.wy + k * ddy, pfx, pfy)
    active = tuple(names[i] for i, (ax, ay, c) in enumerate(rows) if ax * gx + ay * gy - c <= ACTIVE_TOL)
    return _finish(pr, z, grasp_yaw, active, "optimal", "active-set", True)


def _solve_clarabel(pr: _Problem, rows, names, grasp_yaw: float) -> PoseSolution:
    import clarabel
    from scipy import sparse

    Q, b = _qp_arrays(pr)
    H, eps = _constraint_arrays(pr, rows)
    P = sparse.triu(sparse.csc_matrix(2.0 * Q), format="csc")
    if len(rows):
        # unit rows: with the raw rows (norm ~ k) Clarabel can stall at "AlmostSolved" far from the optimum
        norms = np.linalg.norm(H, axis=1)
        A = sparse.csc_matrix(-H / norms[:, None])
        rhs = -eps / norms
        cones = [clarabel.NonnegativeConeT(len(rows))]
    else:
        A, rhs, cones = sparse.csc_matrix((0, 4)), np.zeros(0), []
    # tight tolerances first; on (nearly) duplicated constraint rows they can stall, then the defaults
    for tight in (True, False):
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        if tight:
            settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
            settings.tol_ktratio = 1e-10
        sol = clarabel.DefaultSolver(P, b, A, rhs, cones, settings).solve()
        status = str(sol.status)
        if status == "Solved" or "Infeasible" in status:
            break
    z = tuple(float(x) for x in sol.x)
    if status != "Solved":
        half = 0.5 * pr.scale
        z0 = (pr.tx + half * pr.wx, pr.ty + half * pr.wy, pr.tx, pr.ty)
        g0x, g0y = pr.tx + pr.length * pr.wx, pr.ty + pr.length * pr.wy
        violated = tuple(names[i] for i, (ax, ay, c) in enumerate(rows) if ax * g0x + ay * g0y < c - FEAS_TOL)
        label = "infeasible" if "Infeasible" in status else f"clarabel: {status}"
        return _finish(pr, z0, grasp_yaw, violated, label, "clarabel", False)
    active: tuple[str, ...] = ()
    if len(rows):
        slack = H @ np.array(z) - eps
        duals = np.asarray(sol.z)
        active = tuple(names[i] for i in range(len(rows)) if slack[i] <= 1e-7 and duals[i] > 1e-9)
    return _finish(pr, z, grasp_yaw, active, "optimal", "clarabel", bool(active))


# -- the keypoints.py-compatible entry points ---------------------------------------------------

def keypoints_to_pose(kp: Keypoints, target: np.ndarray, receiver: np.ndarray) -> tuple[np.ndarray, float]:
    """(x_T, theta_T): the grasp point's final xy and the gripper's final yaw, from the
    unconstrained QP (function point on the target, effect direction along x_r - x_t)."""
    sol = solve_pose(kp, target, receiver)
    return sol.grasp_xy, sol.yaw


def keypoints_to_pose_constrained(kp: Keypoints, target: np.ndarray, receiver: np.ndarray, *,
                                  workspace: Workspace | None = DEFAULT_WORKSPACE,
                                  obstacles: Sequence | np.ndarray = (), standoff: float = DEFAULT_STANDOFF,
                                  force_scale: float | None = None) -> tuple[np.ndarray, float]:
    """(x_T, theta_T) with the final grasp point kept in ``workspace`` and ``standoff`` metres from
    every point of ``obstacles``. Raises :class:`PoseInfeasibleError` when no grasp point is
    admissible; call :func:`solve_pose` for the residual and the active constraints."""
    sol = solve_pose(kp, target, receiver, workspace=workspace, obstacles=obstacles, standoff=standoff,
                     force_scale=force_scale)
    if sol.status != "optimal":
        raise PoseInfeasibleError(f"no admissible final grasp point (violated: {', '.join(sol.active)})")
    return sol.grasp_xy, sol.yaw
