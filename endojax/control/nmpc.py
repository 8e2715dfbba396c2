"""Differentiable batched NMPC for the guidewire tip: projected Gauss-Newton in ``lax.scan``.

Problem (single shooting over u = u_0 .. u_{H-1}, states from :mod:`endojax.control.kinematic`):

    min_u  lambda * [ sum_{k=1}^{H-1} |x_k - x_ref_k|^2_Q + T |x_H - x_ref_H|^2_Q ]
           + (1 - lambda) * sum_{k=0}^{H-1} |u_k - u_RL|^2_R
    s.t.   u_min <= u_k <= u_max,   |omega_k| <= kappa_max (|v_k| + eps)          (all k)
           d_C(x_k) <= d_max                                                     (k = 2 .. H)

``Q = diag(q_pos, q_pos, q_vel, q_vel, q_heading)``, ``R = diag(r_v, r_omega)``, ``T`` the terminal
factor, ``lambda = lambda_mpc`` in [0, 1]. Constraints hold for every lambda; lambda = 0 gives the
intent projected onto the admissible set in the R-norm. The x_0 term is constant and left out;
x_1 = f(x_0, u_0) does not depend on u (position integrates the *previous* velocity), so d_C is
constrained from k = 2, the first state the controls can move.

Solver (fixed work, so it jits, vmaps and differentiates; ``method="newton"``, the default):

* d_C by ``outer_iterations`` augmented-Lagrangian (PHR) rounds, with
  ``g_k = (sqrt(d_C(x_k)^2 + delta^2) - sqrt(d_m^2 + delta^2)) / d_m``, d_m = (1 - d_backoff) d_max,
  delta = d_m / 2 (the set d_C <= d_m, but smooth), the term
  ``(1 / (2 rho)) sum_k (max(0, mu_k + rho g_k)^2 - mu_k^2)``, and after each round
  ``mu_k <- clip(mu_k + rho_k g_k, 0, multiplier_max)`` and ``rho_k <- min(rho_growth rho_k, rho_max)``
  where g_k > 1e-4 (per-constraint penalties);
* in each round ``inner_iterations`` projected Gauss-Newton iterations (:func:`_run_newton`): an
  O(H^2) closed-form Gauss-Newton model (:func:`_gauss_newton`), a projected-gradient Cauchy point
  in the model's Gershgorin diagonal, a Newton step in the subspace left free by the control
  constraints active there (per step: free, along one edge, fixed), and a parallel line search
  over a few step lengths (all candidates evaluated at once, the lowest AL value kept: monotone);
* control constraints exact at every iterate by projection
  (:func:`~endojax.control.projection.project`, in the diagonal metric);
* eps homotopy (``homotopy_rounds``): the first rounds use a control set whose pinch at v = 0 is
  opened (see :func:`_homotopy_eps`), so v_k can change sign; the later rounds use the true set;
* multi-start (``starts``): from the intent (or the warm start), the centreline-following controls,
  u = 0 and a retracting intent at once (vmapped); the feasible result (d_C to 1e-3 d_max) of lowest
  cost is kept, else the least violating one. The problem is non-convex (heading, the two-sided
  control set, the tube), and these starts reach different local minima;
* warm start: :func:`shift` drops the executed u_0 and shifts controls and multipliers.

``method="fista"`` keeps the earlier first-order solver (FISTA with adaptive restart in the same
diagonal metric, ``step_scale``/``step_growth``): cheaper iterations, but it needs hundreds of
them and missed the IPOPT comparison targets.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from endojax.control import kinematic
from endojax.control.projection import box_violation, curvature_violation, project


@dataclasses.dataclass(frozen=True)
class NMPCConfig:
    """NMPC refinement settings. Units: mm, s, rad.

    Limits: |v_insert| <= 35 mm/s, |omega| <= 3.14 rad/s. ``kappa_max_rad_mm = 0.2`` allows turning
    radii down to 5 mm: about the bend radius of a J-tip guidewire and of small supra-aortic branch
    take-offs, so it forbids kinking turns but not the turns the anatomy needs. With
    ``eps_mm_s = 1`` the tip can still rotate at kappa * eps = 0.2 rad/s while standing still.

    Weights: R normalises the intent error by the actuator range (1/35^2, 1/3.14^2), and
    ``q_position = 1/(5 mm)^2`` makes a 5 mm tracking error weigh like a full-range action error;
    ``q_velocity`` uses the speed range, ``q_heading`` 1/rad^2, and the terminal state counts
    ``terminal_weight`` times. ``lambda_mpc = 0.1`` is the refinement weight the method selected.
    """

    horizon: int = 20
    dt_s: float = 1.0 / 7.5  # one fluoroscopy frame
    smoothing: float = 0.5  # a in (0, 1)
    v_min_mm_s: float = -35.0  # retraction limit
    v_max_mm_s: float = 35.0
    omega_min_rad_s: float = -3.14
    omega_max_rad_s: float = 3.14
    kappa_max_rad_mm: float = 0.2
    eps_mm_s: float = 1.0
    d_max_mm: float = 2.0
    d_backoff: float = 2e-3  # the solver aims at d_C <= (1 - d_backoff) d_max (AL ends slightly outside)
    v_ref_mm_s: float = 15.0  # speed of the reference along the centreline
    lambda_mpc: float = 0.1
    q_position_per_mm2: float = 0.04
    q_velocity_s2_per_mm2: float = 1.0 / 35.0**2
    q_heading_per_rad2: float = 1.0
    terminal_weight: float = 5.0
    r_v_s2_per_mm2: float = 1.0 / 35.0**2
    r_omega_s2_per_rad2: float = 1.0 / 3.14**2
    outer_iterations: int = 16
    inner_iterations: int = 4
    rho_init: float = 10.0
    rho_growth: float = 4.0
    rho_max: float = 1.0e5
    multiplier_max: float = 1.0e4
    step_scale: float = 4.0  # largest step factor (1 = the Gauss-Newton Gershgorin step)
    step_growth: float = 1.25  # step factor growth after an accepted step
    starts: tuple = ("reference", "still", "retract")  # extra starts besides the intent / warm start
    homotopy_rounds: int = 3
    homotopy_iterations: int = 0  # iterations in each opened round (0: inner_iterations, one scan)
    scan_unroll: int = 1
    method: str = "newton"  # "newton" (projected Gauss-Newton) or "fista"
    line_search: tuple = (1.0, 0.5, 0.25, 0.1, 0.03)  # Newton step factors tried at once
    gradient_steps: tuple = (0.1, 0.01)  # shorter projected-gradient steps tried alongside
    near_rho: float = 10.0  # penalty curvature counted for inactive but near d_C terms
    segment_window: int = 6  # centreline segments near each state searched inside an AL round (0: all)
    damping: float = 1e-4  # Levenberg term on the Gauss-Newton diagonal (relative)

    def __post_init__(self):
        def bad(field, value, need):
            raise ValueError(f"NMPCConfig.{field}={value!r}: {need}")

        if int(self.horizon) < 2:
            bad("horizon", self.horizon, "need an integer >= 2")
        if not self.dt_s > 0:
            bad("dt_s", self.dt_s, "need a positive step in s")
        if not 0.0 < self.smoothing < 1.0:
            bad("smoothing", self.smoothing, "the smoothing factor a must lie in (0, 1)")
        if not self.v_min_mm_s <= 0.0 <= self.v_max_mm_s:
            bad("v_min_mm_s/v_max_mm_s", (self.v_min_mm_s, self.v_max_mm_s), "need v_min <= 0 <= v_max")
        if not self.omega_min_rad_s <= 0.0 <= self.omega_max_rad_s:
            bad(
                "omega_min_rad_s/omega_max_rad_s",
                (self.omega_min_rad_s, self.omega_max_rad_s),
                "need omega_min <= 0 <= omega_max",
            )
        for f in ("kappa_max_rad_mm", "eps_mm_s", "v_ref_mm_s"):
            if not getattr(self, f) >= 0:
                bad(f, getattr(self, f), "need a value >= 0")
        if not 0.0 <= self.d_backoff < 0.5:
            bad("d_backoff", self.d_backoff, "need a fraction in [0, 0.5)")
        if not self.d_max_mm > 0:
            bad("d_max_mm", self.d_max_mm, "need a positive distance in mm")
        if not 0.0 <= self.lambda_mpc <= 1.0:
            bad("lambda_mpc", self.lambda_mpc, "need a weight in [0, 1]")
        for f in ("q_position_per_mm2", "q_velocity_s2_per_mm2", "q_heading_per_rad2", "terminal_weight"):
            if not getattr(self, f) >= 0:
                bad(f, getattr(self, f), "need a weight >= 0")
        for f in ("r_v_s2_per_mm2", "r_omega_s2_per_rad2", "rho_init", "step_scale"):
            if not getattr(self, f) > 0:
                bad(f, getattr(self, f), "need a value > 0")
        if not 0 <= int(self.homotopy_rounds) < int(self.outer_iterations):
            bad("homotopy_rounds", self.homotopy_rounds, "need 0 <= homotopy_rounds < outer_iterations")
        if int(self.homotopy_iterations) < 0:
            bad("homotopy_iterations", self.homotopy_iterations, "need an integer >= 0")
        for f in ("outer_iterations", "inner_iterations", "scan_unroll"):
            if int(getattr(self, f)) < 1:
                bad(f, getattr(self, f), "need an integer >= 1")
        if not self.rho_growth >= 1.0 or not self.rho_max >= self.rho_init:
            bad("rho_growth/rho_max", (self.rho_growth, self.rho_max), "need rho_growth >= 1, rho_max >= rho_init")
        for name in self.starts:
            if name not in START_NAMES:
                bad("starts", self.starts, f"unknown start {name!r}; choose from {START_NAMES}")
        if self.method not in ("newton", "fista"):
            bad("method", self.method, "choose 'newton' or 'fista'")
        if not self.line_search or not all(t > 0 for t in self.line_search):
            bad("line_search", self.line_search, "need positive step factors")
        if not self.step_growth >= 1.0:
            bad("step_growth", self.step_growth, "need a factor >= 1")

    def replace(self, **changes) -> "NMPCConfig":
        return dataclasses.replace(self, **changes)

    @property
    def u_min(self) -> np.ndarray:
        """(2,) lower control bounds [mm/s, rad/s]."""
        return np.array([self.v_min_mm_s, self.omega_min_rad_s])

    @property
    def u_max(self) -> np.ndarray:
        """(2,) upper control bounds [mm/s, rad/s]."""
        return np.array([self.v_max_mm_s, self.omega_max_rad_s])


def default_config(**overrides) -> NMPCConfig:
    """The default :class:`NMPCConfig`, with optional field overrides."""
    return NMPCConfig(**overrides)


class CostWeights(NamedTuple):
    """Cost weights as arrays (a pytree, so they can be traced and differentiated).

    ``lambda_mpc`` () in [0, 1]; ``q`` (5,) state weights [1/mm^2, 1/mm^2, s^2/mm^2, s^2/mm^2,
    1/rad^2]; ``terminal`` () factor on Q at x_H; ``r`` (2,) control weights [s^2/mm^2, s^2/rad^2],
    positive (R also defines the norm of the projected intent).
    """

    lambda_mpc: jax.Array
    q: jax.Array
    terminal: jax.Array
    r: jax.Array


def cost_weights(config: NMPCConfig, dtype=None) -> CostWeights:
    """The :class:`CostWeights` of a config."""
    dtype = dtype or jnp.result_type(float)
    c = config
    q = [c.q_position_per_mm2] * 2 + [c.q_velocity_s2_per_mm2] * 2 + [c.q_heading_per_rad2]
    return CostWeights(
        lambda_mpc=jnp.asarray(c.lambda_mpc, dtype),
        q=jnp.asarray(q, dtype),
        terminal=jnp.asarray(c.terminal_weight, dtype),
        r=jnp.asarray([c.r_v_s2_per_mm2, c.r_omega_s2_per_rad2], dtype),
    )


class WarmStart(NamedTuple):
    """Solver state carried between receding-horizon steps.

    u: (H, 2) initial controls; multipliers: (H - 1,) AL multipliers of d_C at x_2 .. x_H;
    valid: () bool, False means a cold start from the intent (u_RL repeated).
    """

    u: jax.Array
    multipliers: jax.Array
    valid: jax.Array


def cold_start(config: NMPCConfig, dtype=None) -> WarmStart:
    """A :class:`WarmStart` that makes :func:`solve` start from the intent."""
    dtype = dtype or jnp.result_type(float)
    h = config.horizon
    return WarmStart(jnp.zeros((h, 2), dtype), jnp.zeros((h - 1,), dtype), jnp.asarray(False))


class Solution(NamedTuple):
    """Result of :func:`solve` (shapes for one instance; vmap adds leading axes).

    u: (H, 2) controls (u[0] is executed); x: (H + 1, 5) predicted states; cost: () objective J
    without constraint terms; multipliers: (H - 1,) updated AL multipliers; grad_norm: () D-norm of
    the projected-gradient step of the final AL subproblem (0 at a stationary point);
    d_violation_mm: () max over k = 2..H of max(0, d_C(x_k) - d_max); box_violation: () in
    control units; curvature_violation_rad_s: () max_k max(0, |omega_k| - kappa (|v_k| + eps));
    start: () index of the start kept (0 intent / warm start, 1 centreline-following).
    """

    u: jax.Array
    x: jax.Array
    cost: jax.Array
    multipliers: jax.Array
    grad_norm: jax.Array
    d_violation_mm: jax.Array
    box_violation: jax.Array
    curvature_violation_rad_s: jax.Array
    start: jax.Array


def shift(solution: Solution) -> WarmStart:
    """Receding horizon: drop the executed step, repeat the last one."""
    u = jnp.concatenate([solution.u[1:], solution.u[-1:]], axis=0)
    mu = jnp.concatenate([solution.multipliers[1:], solution.multipliers[-1:]], axis=0)
    return WarmStart(u, mu, jnp.ones((), bool))


def _state_weights(config: NMPCConfig, w: CostWeights) -> jax.Array:
    """(H, 5) weights of the state errors at x_1 .. x_H (lambda and terminal factor included)."""
    per_step = jnp.ones((config.horizon,), w.q.dtype).at[-1].set(w.terminal)
    return w.lambda_mpc * per_step[:, None] * w.q[None, :]


def objective(config: NMPCConfig, u, x0, u_rl, x_ref, weights: CostWeights | None = None):
    """The NMPC objective J(u) (no constraint terms) and the predicted states.

    Args:
      u: (H, 2) controls; x0: (5,); u_rl: (2,); x_ref: (H + 1, 5).

    Returns:
      (J (), x (H + 1, 5)).
    """
    w = cost_weights(config, u.dtype) if weights is None else weights
    mats = kinematic.rollout_matrices(config.horizon, config.dt_s, config.smoothing)
    x = kinematic.rollout_closed_form(x0, u, mats)
    err = x[1:] - x_ref[1:]
    j = jnp.sum(_state_weights(config, w) * err**2) + (1.0 - w.lambda_mpc) * jnp.sum(w.r * (u - u_rl) ** 2)
    return j, x


def reference_controls(config: NMPCConfig, x0: jax.Array, x_ref: jax.Array) -> jax.Array:
    """(H, 2) controls that follow the reference: its speed, and the turn rate of its heading.

    Used as the second start of the multi-start (projected onto the admissible set by the solver).
    """
    speed = jnp.sqrt(jnp.sum(x_ref[:-1, 2:4] ** 2, axis=-1))
    heading = jnp.concatenate([x0[4:5], x_ref[1:, 4]])
    omega = jnp.diff(heading) / config.dt_s
    return jnp.stack([speed, omega], axis=-1)


START_NAMES = ("reference", "still", "retract")


def _extra_start(config: NMPCConfig, name: str, x0, u_rl, x_ref) -> jax.Array:
    """(H, 2) an extra initial guess: "reference" (centreline-following controls, see
    :func:`reference_controls`), "still" (u = 0: either sign of v is one step away), or
    "retract" (the intent with v reversed on the first half of the horizon)."""
    h = config.horizon
    if name == "reference":
        return reference_controls(config, x0, x_ref)
    if name == "still":
        return jnp.zeros((h, 2), x0.dtype)
    if name == "retract":
        u = jnp.broadcast_to(u_rl, (h, 2))
        sign = jnp.where(jnp.arange(h) < h // 2, -1.0, 1.0).astype(x0.dtype)
        return u.at[:, 0].multiply(sign)
    raise ValueError(f"NMPCConfig.starts: unknown start {name!r}; choose from {START_NAMES}")


class _Data(NamedTuple):
    x0: jax.Array
    u_rl: jax.Array
    x_ref: jax.Array
    seg: kinematic.Segments
    sw: jax.Array  # (H, 5) state weights
    rw: jax.Array  # (2,) (1 - lambda) r
    r: jax.Array  # (2,) r: the metric of the projected intent
    gram: tuple = ()  # constant Gram matrices of the Gauss-Newton model (see _gram)
    window: kinematic.Segments | None = None  # (H - 1, W) segments near each constrained state, or None: all


def _gram(config: NMPCConfig, mats, sw: jax.Array) -> tuple:
    """(H, H) matrices M^T diag(2 w) M of the position and velocity rows (x, y, vx, vy) and the
    constant heading block of the Gauss-Newton Hessian; they depend on the weights only."""
    dtype = sw.dtype
    pos = jnp.asarray(mats.position[1:], dtype)
    vel = jnp.asarray(mats.velocity[1:], dtype)
    head = jnp.asarray(mats.heading[1:], dtype)
    out = [m.T @ (2.0 * sw[:, i : i + 1] * m) for i, m in ((0, pos), (1, pos), (2, vel), (3, vel))]
    return tuple(out) + (head.T @ (2.0 * sw[:, 4:5] * head),)


def _predict(mats, d: _Data, u):
    return kinematic.rollout_components(d.x0, u[:, 0], u[:, 1], mats)


def _cost(d: _Data, comps, u):
    j = jnp.sum(d.rw * (u - d.u_rl) ** 2)
    for i in range(5):
        j = j + jnp.sum(d.sw[:, i] * (comps[i][1:] - d.x_ref[1:, i]) ** 2)
    return j


def _dist_residual(config: NMPCConfig, d: _Data, comps):
    """(H - 1,) g_k for x_2 .. x_H (see the module docstring); g <= 0 iff d_C <= d_max."""
    if d.window is None:
        d2 = kinematic.sq_distance_to_segments(comps[0][2:], comps[1][2:], d.seg)
    else:
        d2 = kinematic.sq_distance_to_window(comps[0][2:], comps[1][2:], d.window)
    dm = config.d_max_mm * (1.0 - config.d_backoff)
    delta2 = 0.25 * dm * dm
    return (jnp.sqrt(d2 + delta2) - float(np.sqrt(dm * dm + delta2))) / dm


# g at d_C = d_max / 2 (with delta = d_max / 2): (sqrt(1/2) - sqrt(5/4)) / 1.
_G_NEAR = float(np.sqrt(0.5) - np.sqrt(1.25))


def _al(config, mats, d: _Data, u, mu, rho):
    comps = _predict(mats, d, u)
    g = _dist_residual(config, d, comps)
    return _cost(d, comps, u) + jnp.sum((jnp.maximum(mu + rho * g, 0.0) ** 2 - mu * mu) / (2.0 * rho))


def _al_position_weights(config, mats, d: _Data, u, mu, rho):
    """(H,) extra position weights at x_1..x_H that bound the AL term's Gauss-Newton curvature.

    The Hessian in p of (1/2rho) max(0, mu + rho g)^2 is at most
    (rho |grad g|^2 + (mu + rho g)_+ |hess g|) I, with |grad g|^2 <= 1/d_max^2 and
    |hess g| <= 2/d_max^2 (delta = d_max/2). Counted where the constraint is active or near
    (d_C >= d_max/2, or mu > 0) at the start of a round; the step test covers states that enter the
    active set later.
    """
    g = _dist_residual(config, d, _predict(mats, d, u))
    near = (g >= _G_NEAR) | (mu > 0)
    dm2 = (config.d_max_mm * (1.0 - config.d_backoff)) ** 2
    w_al = jnp.where(near, 0.5 * (rho + 2.0 * jnp.maximum(mu + rho * g, 0.0)) / dm2, 0.0)
    return jnp.concatenate([jnp.zeros((1,), u.dtype), w_al])  # x_1 is not constrained


def _metric(config, mats, d: _Data, speed, w_al):
    """(H, 2) upper bound of the absolute row sums of the Gauss-Newton Hessian (cost + AL bound).

    With P the position matrix, |d pos_k / d v_j| = P[k, j] and
    |d pos_k / d omega_a| <= dt sum_{j > a} P[k, j] |v_j| (likewise the velocity matrix, and
    dt [a < k] for heading). Cauchy-Schwarz bounds every Gauss-Newton entry by a product of these,
    so the row sums have a closed form of a few (H, H) products: cheap enough for every
    iteration, which matters because the omega columns scale with |v|.

    Args:
      speed: (H,) |v_k| in mm/s at the point; w_al: (H,) from :func:`_al_position_weights`.
    """
    h, dt = config.horizon, config.dt_s
    dtype = speed.dtype
    pos = jnp.asarray(mats.position[1:], dtype)  # (H, H) [k, j] for states x_1..x_H
    vel = jnp.asarray(mats.velocity[1:], dtype)
    idx = np.arange(h)
    later = jnp.asarray(idx[:, None] > idx[None, :], dtype)  # [j, a] = j > a
    head = dt * (idx[None, :] < idx[:, None] + 1)  # [k, a] = dt [a < k], k = 1..H
    head_w = jnp.asarray(head * head.sum(axis=1, keepdims=True), dtype)  # head[k, a] * sum_b head[k, b]
    col = 1.0 + jnp.asarray(dt * idx, dtype) * speed  # column sums of |J| per v_j: itself and the omegas before it
    wp = jnp.maximum(d.sw[:, 0], d.sw[:, 1]) + w_al
    wv = jnp.maximum(d.sw[:, 2], d.sw[:, 3])
    c = jnp.sum((wp * jnp.sum(pos * col, axis=1))[:, None] * pos, axis=0)
    c = c + jnp.sum((wv * jnp.sum(vel * col, axis=1))[:, None] * vel, axis=0)  # (H,) [j]
    row_v = 2.0 * c
    row_w = 2.0 * dt * jnp.sum(later * (speed * c)[:, None], axis=0) + 2.0 * jnp.sum(d.sw[:, 4:5] * head_w, axis=0)
    row = jnp.stack([row_v, row_w], axis=-1) + 2.0 * d.rw
    # Floor keeps the metric positive where a control has no effect at all (e.g. lambda = 1).
    return jnp.maximum(row, 1e-6 * jnp.max(row) + 1e-12)


def _homotopy_eps(config: NMPCConfig, rnd: int) -> float:
    """eps (mm/s) of the control set in AL round ``rnd``: opened, then closed to the true eps.

    The set pinches to |omega| <= kappa eps at v = 0, so a projected method cannot move a v_k from
    one sign to the other while omega_k is large (e.g. to retract the first step). The first
    ``homotopy_rounds`` rounds widen the pinch geometrically, from an eps at which the curvature
    bound does not bind (max |omega| / kappa) down to the true eps; later rounds use the true set.
    """
    n = config.homotopy_rounds
    eps = config.eps_mm_s
    if rnd >= n or config.kappa_max_rad_mm <= 0:
        return eps
    w_max = max(abs(config.omega_min_rad_s), abs(config.omega_max_rad_s))
    e_open = max(w_max / config.kappa_max_rad_mm, eps, 1e-3)
    e_true = max(eps, 1e-3)
    return float(e_open * (e_true / e_open) ** (rnd / n))


def _run(config, mats, d: _Data, u, mu, lo, hi):
    """All AL rounds from one start (nested ``lax.scan``: rounds outside, FISTA inside).

    Returns (u, mu_next, mu_last, rho_last, metric_last): the final controls, the updated
    multipliers, and the multipliers, penalties and metric of the last round's subproblem.
    """
    dtype = u.dtype
    kappa = config.kappa_max_rad_mm
    al_value = lambda uu, mu, rho: _al(config, mats, d, uu, mu, rho)  # noqa: E731
    al_value_and_grad = jax.value_and_grad(al_value)
    eps_schedule = jnp.asarray([_homotopy_eps(config, r) for r in range(config.outer_iterations)], dtype)

    def round_(carry, eps, n_inner):
        u, mu, rho, alpha = carry
        w_al = _al_position_weights(config, mats, d, u, mu, rho)

        def body(carry, _):
            u_prev, y, t, alpha = carry
            metric = _metric(config, mats, d, jnp.abs(y[:, 0]), w_al)
            phi_y, grad_y = al_value_and_grad(y, mu, rho)
            u_try = project(y - (alpha / metric) * grad_y, lo, hi, kappa, eps, metric)
            step = u_try - y
            # Sufficient decrease for step factor alpha in the D-norm; on failure keep the previous
            # iterate, halve alpha and drop momentum.
            model = phi_y + jnp.sum(grad_y * step) + 0.5 / alpha * jnp.sum(metric * step * step)
            ok = al_value(u_try, mu, rho) <= model + 1e-6 * jnp.abs(phi_y)
            u_new = jnp.where(ok, u_try, u_prev)
            # Adaptive restart: also drop momentum when it points against the projected step.
            restart = (~ok) | (jnp.sum(metric * (y - u_new) * (u_new - u_prev)) > 0.0)
            t_next = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
            beta = jnp.where(restart, 0.0, (t - 1.0) / t_next)
            y_new = u_new + beta * (u_new - u_prev)
            alpha = jnp.where(ok, jnp.minimum(alpha * config.step_growth, config.step_scale), 0.5 * alpha)
            return (u_new, y_new, jnp.where(restart, jnp.ones_like(t), t_next), alpha), None

        (u, _, _, alpha), _ = jax.lax.scan(
            body, (u, u, jnp.ones((), dtype), alpha), None, length=n_inner, unroll=config.scan_unroll
        )
        metric = _metric(config, mats, d, jnp.abs(u[:, 0]), w_al)
        g = _dist_residual(config, d, _predict(mats, d, u))
        mu_next = jnp.clip(mu + rho * g, 0.0, config.multiplier_max)
        # Stiffen only the constraints still violated (by more than 1e-4 in g units, ~1e-4 d_max).
        rho_next = jnp.where(g > 1e-4, jnp.minimum(rho * config.rho_growth, config.rho_max), rho)
        return (u, mu_next, rho_next, alpha), (mu, rho, metric)

    rho = jnp.full(mu.shape, config.rho_init, dtype)  # one penalty per constraint
    alpha = jnp.asarray(config.step_scale, dtype)
    carry = (u, mu, rho, alpha)
    n_h = config.homotopy_rounds
    if n_h > 0:  # the opened rounds, where the sign pattern of v is settled, get their own length
        n_inner = config.homotopy_iterations or config.inner_iterations
        carry, _ = jax.lax.scan(functools.partial(round_, n_inner=n_inner), carry, eps_schedule[:n_h])
    carry, (mus, rhos, metrics) = jax.lax.scan(
        functools.partial(round_, n_inner=config.inner_iterations), carry, eps_schedule[n_h:]
    )
    u, mu = carry[0], carry[1]
    return u, mu, mus[-1], rhos[-1], metrics[-1]



# ----------------------------------------------------------------------------- projected Newton


def _after(m: jax.Array) -> jax.Array:
    """m @ L with L[j, a] = [j > a]: sum over the later columns, (..., H) -> (..., H).

    A product with the constant triangle rather than a cumulative sum: XLA:CPU lowers cumsum to a
    reduce-window, which was most of the Gauss-Newton model's time.
    """
    h = m.shape[-1]
    later = jnp.asarray(np.arange(h)[:, None] > np.arange(h)[None, :], m.dtype)
    return m @ later


def _gauss_newton(config, mats, d: _Data, u, mu, rho):
    """Gauss-Newton model of the AL function at u (H, 2): (grad (2H,), hess (2H, 2H), metric (H, 2)).

    Controls are flattened as [v_0, omega_0, v_1, ...]. With c_j = v_j cos(theta_j), s_j = v_j
    sin(theta_j), a position or velocity row block M of the rollout has Jacobians
    d(M c)/dv = M diag(cos), d(M c)/domega = -dt M diag(s) L (and +dt M diag(c) L for the y rows),
    L[j, a] = [j > a]. So with the constant Gram matrices G = M^T diag(2 w) M (:func:`_gram`) the
    Hessian blocks are O(H^2) elementwise products and cumulative sums:

        H_vv = cos G_x cos + sin G_y sin,   H_vw = dt (-cos G_x s + sin G_y c) L,
        H_ww = dt^2 L^T (s G_x s + c G_y c) L    (diagonal factors written as vectors),

    plus the constant heading block, 2 (1 - lambda) R on the diagonal, and for the d_C terms
    rho grad g grad g^T where the AL term is active, and also (penalty capped at ``near_rho``) where
    it is near (d_C >= d_max / 2): there the model expects the wall and does not propose steps that
    run into it. ``metric``: absolute row sums of the (damped) Hessian, a diagonal majorant
    (Gershgorin) for the projected-gradient (Cauchy) step.
    """
    h, dt = config.horizon, config.dt_s
    dtype = u.dtype
    v, w = u[:, 0], u[:, 1]
    comps = _predict(mats, d, u)
    cos, sin = jnp.cos(comps[4][:-1]), jnp.sin(comps[4][:-1])
    c, s = v * cos, v * sin
    gpx, gpy, gvx, gvy, ghead = d.gram
    err = [comps[i][1:] - d.x_ref[1:, i] for i in range(5)]
    pos = jnp.asarray(mats.position[1:], dtype)
    vel = jnp.asarray(mats.velocity[1:], dtype)
    head = jnp.asarray(mats.heading[1:], dtype)
    # Gradient of the cost: J^T (2 w err), per block M^T (2 w err) first.
    bx = pos.T @ (2.0 * d.sw[:, 0] * err[0]) 
    by = pos.T @ (2.0 * d.sw[:, 1] * err[1])
    bvx = vel.T @ (2.0 * d.sw[:, 2] * err[2])
    bvy = vel.T @ (2.0 * d.sw[:, 3] * err[3])
    grad_v = cos * (bx + bvx) + sin * (by + bvy) + 2.0 * d.rw[0] * (v - d.u_rl[0])
    grad_w = dt * _after(-s * (bx + bvx) + c * (by + bvy)) + head.T @ (2.0 * d.sw[:, 4] * err[4])
    grad_w = grad_w + 2.0 * d.rw[1] * (w - d.u_rl[1])
    # Hessian blocks.
    gx, gy = gpx + gvx, gpy + gvy
    hvv = cos[:, None] * gx * cos[None, :] + sin[:, None] * gy * sin[None, :]
    hvw = dt * _after(-cos[:, None] * gx * s[None, :] + sin[:, None] * gy * c[None, :])
    kww = s[:, None] * gx * s[None, :] + c[:, None] * gy * c[None, :]
    hww = dt * dt * _after(_after(kww).T).T + ghead
    # The x and y Gram matrices are sums of the position and velocity ones: one set of products.
    # d_C terms: g_k depends on p_k only, so its gradient is (dg/dx_k) J_x[k] + (dg/dy_k) J_y[k].
    g, pullback = jax.vjp(lambda px, py: _dist_residual(config, d, (px, py)), comps[0], comps[1])
    ngx, ngy = pullback(jnp.ones_like(g))  # one point per g_k: the vjp of ones is every gradient
    ngx, ngy = ngx[2:], ngy[2:]
    m2 = jnp.asarray(mats.position[2:], dtype)
    jg_v = m2 * (ngx[:, None] * cos[None, :] + ngy[:, None] * sin[None, :])
    jg_w = dt * _after(m2 * (-ngx[:, None] * s[None, :] + ngy[:, None] * c[None, :]))
    z = mu + rho * g
    active = z > 0
    near = active | (g >= _G_NEAR)
    za = jnp.where(active, z, 0.0)
    grad_v = grad_v + jg_v.T @ za
    grad_w = grad_w + jg_w.T @ za
    wn = jnp.where(near, jnp.where(active, rho, jnp.minimum(rho, config.near_rho)), 0.0)
    hvv = hvv + jg_v.T @ (wn[:, None] * jg_v)
    hvw = hvw + jg_v.T @ (wn[:, None] * jg_w)
    hww = hww + jg_w.T @ (wn[:, None] * jg_w)
    hess = jnp.stack([jnp.stack([hvv, hvw], -1), jnp.stack([hvw.T, hww], -1)], 1).reshape(2 * h, 2 * h)
    hess = hess + jnp.diag(jnp.broadcast_to(2.0 * d.rw, (h, 2)).reshape(-1))
    grad = jnp.stack([grad_v, grad_w], -1).reshape(-1)
    diag = jnp.diagonal(hess)
    hess = hess + jnp.diag(config.damping * diag + 1e-9 * jnp.max(diag) + 1e-12)
    metric = jnp.sum(jnp.abs(hess), axis=1).reshape(h, 2)
    return grad, hess, metric


def _active_projector(config, u, eps, lo, hi):
    """(H, 2, 2) projector onto the directions along which u (H, 2) can move without leaving S.

    Per step: the identity inside, I - n n^T on one active edge (unit normal n), 0 at a vertex.
    Edges: the v and omega box and the two curvature lines |omega| = kappa (|v| + eps); v = 0 is not
    an edge of the union. At v = 0 on a curvature line the step is treated as a vertex.
    """
    v, w = u[:, 0], u[:, 1]
    kappa = config.kappa_max_rad_mm
    span_v = hi[0] - lo[0]
    span_w = hi[1] - lo[1]
    tol_v, tol_w = 1e-5 * span_v, 1e-5 * span_w
    lim = kappa * (jnp.abs(v) + eps)
    sgn = jnp.sign(v)
    one, zero = jnp.ones_like(v), jnp.zeros_like(v)
    # (H, 6) activity and (H, 6, 2) outward normals (not normalised).
    act = jnp.stack([v >= hi[0] - tol_v, v <= lo[0] + tol_v, w >= hi[1] - tol_w, w <= lo[1] + tol_w,
                     w >= lim - tol_w, w <= -lim + tol_w], axis=-1)
    nv = jnp.stack([one, -one, zero, zero, -kappa * sgn, -kappa * sgn], axis=-1)
    nw = jnp.stack([zero, zero, one, -one, one, -one], axis=-1)
    norm = jnp.sqrt(nv * nv + nw * nw)
    nv, nw = nv / norm, nw / norm
    first = jnp.arange(6) == jnp.argmax(act, axis=-1)[:, None]  # one-hot, not a gather (XLA:CPU)
    n1v = jnp.sum(jnp.where(first, nv, 0.0), axis=-1)
    n1w = jnp.sum(jnp.where(first, nw, 0.0), axis=-1)
    # A vertex when two active normals point in different directions (parallel ones, like both
    # omega bounds of a zero-width box, fix one direction only); the pinch at v = 0 counts as one.
    cross = jnp.abs(n1v[:, None] * nw - n1w[:, None] * nv)
    vertex = jnp.any(act & (cross > 1e-6), axis=-1) | ((v == 0.0) & (act[:, 4] | act[:, 5]))
    any_active = jnp.any(act, axis=-1)
    n = jnp.stack([n1v, n1w], axis=-1)
    eye = jnp.eye(2, dtype=u.dtype)
    p_edge = eye - n[:, :, None] * n[:, None, :]
    return jnp.where(vertex[:, None, None], 0.0 * eye, jnp.where(any_active[:, None, None], p_edge, eye))


def _newton_step(config, mats, d: _Data, u, mu, rho, eps, lo, hi):
    """One projected Gauss-Newton iteration (see :func:`_run_newton`); returns (u_next, metric)."""
    dtype = u.dtype
    h = config.horizon
    kappa = config.kappa_max_rad_mm
    ts = jnp.asarray(config.line_search, dtype)
    gs = jnp.asarray(config.gradient_steps, dtype)
    grad, hess, metric = _gauss_newton(config, mats, d, u, mu, rho)
    g2 = grad.reshape(h, 2)
    u_c = project(u - g2 / metric, lo, hi, kappa, eps, metric)
    s_c = (u_c - u).reshape(-1)
    proj = _active_projector(config, u_c, eps, lo, hi)  # (H, 2, 2)
    g_c = (grad + hess @ s_c).reshape(h, 2)
    # P H P + (I - P) with the block-diagonal P, block by block (2 x 2 blocks).
    php = jnp.einsum("kab,kbmc,mdc->kamd", proj, hess.reshape(h, 2, h, 2), proj)
    comp = jnp.eye(2, dtype=dtype) - proj  # (H, 2, 2)
    a = (php + jnp.einsum("kab,km->kamb", comp, jnp.eye(h, dtype=dtype))).reshape(2 * h, 2 * h)
    rhs = -jnp.einsum("kab,kb->ka", proj, g_c).reshape(-1)
    step = jnp.linalg.solve(a, rhs).reshape(h, 2)
    # Newton candidates from the Cauchy point, and shorter projected-gradient steps (safeguard).
    c_newton = project(u_c[None] + ts[:, None, None] * step[None], lo, hi, kappa, eps, metric[None])
    c_grad = project(u[None] - gs[:, None, None] * g2[None] / metric[None], lo, hi, kappa, eps, metric[None])
    cands = jnp.concatenate([u[None], u_c[None], c_newton, c_grad], axis=0)
    vals = jax.vmap(lambda uu: _al(config, mats, d, uu, mu, rho))(cands)
    vals = jnp.where(jnp.isfinite(vals), vals, jnp.inf)
    best = jnp.arange(cands.shape[0]) == jnp.argmin(vals)
    return jnp.sum(jnp.where(best[:, None, None], cands, 0.0), axis=0), metric


def _with_window(config, mats, d: _Data, u) -> _Data:
    """d with a window of ``segment_window`` segments around the nearest one of each x_2..x_H at u.

    The full nearest-segment search (O(H M)) runs once per AL round; the iterations inside the round
    measure d_C to the window only (O(H W)). A distance to fewer segments is never smaller, so the
    window errs on the safe side; the final check of a solution uses all segments.
    """
    n_seg = d.seg.ax.shape[0]
    wlen = int(config.segment_window)
    if wlen <= 0 or wlen >= n_seg:
        return d
    comps = _predict(mats, d, u)
    j = kinematic.nearest_segment(comps[0][2:], comps[1][2:], d.seg)  # (H - 1,)
    start = jnp.clip(j - (wlen - 1) // 2, 0, n_seg - wlen)
    idx = jax.lax.stop_gradient(start[:, None] + jnp.arange(wlen))
    # Gathered once per round: the evaluations inside it then touch (H - 1, W) arrays only.
    return d._replace(window=kinematic.Segments(*(jnp.take(a, idx) for a in d.seg)))


def _run_newton(config, mats, d: _Data, u, mu, lo, hi):
    """AL rounds of projected Gauss-Newton iterations from one start (nested ``lax.scan``).

    One iteration (:func:`_newton_step`), with the Gauss-Newton model (g, H) of the AL function at u
    (:func:`_gauss_newton`):

    1. Cauchy point ``u_c = P_D(u - g / D)`` with D the absolute row sums of H (Gershgorin: the
       projected gradient step that decreases the Gauss-Newton model), P_D the exact projection in
       the D-norm;
    2. the constraints active at u_c fix a subspace (per step: free, along one edge, or fixed, a
       block-diagonal projector P); the Newton step of the model in that subspace,
       ``(P H P + I - P) s = -P grad m(u_c)`` (one dense 2H x 2H solve);
    3. candidates u, u_c, ``P_D(u_c + t s)`` for the ``line_search`` factors t and
       ``P_D(u - t g / D)`` for the ``gradient_steps`` factors (a safeguard where the model is
       poor, e.g. at a wall it does not see yet) are all evaluated at once (no sequential
       backtracking) and the one of lowest AL value is kept: monotone descent.

    Each round first projects u onto its (homotopy) control set and fixes a window of
    ``segment_window`` centreline segments around each state for d_C (:func:`_with_window`).

    Returns (u, mu_next, mu_last, rho_last, metric_last) like :func:`_run`.
    """
    dtype = u.dtype
    h = config.horizon
    kappa = config.kappa_max_rad_mm
    eps_schedule = [_homotopy_eps(config, r) for r in range(config.outer_iterations)]
    def round_(carry, eps, n_inner):
        u, mu, rho = carry
        u = project(u, lo, hi, kappa, eps, d.r)  # the set of this round (the homotopy changes it)
        dw = _with_window(config, mats, d, u)

        def body(u, _):
            u, _ = _newton_step(config, mats, dw, u, mu, rho, eps, lo, hi)
            return u, None

        u, _ = jax.lax.scan(body, u, None, length=n_inner, unroll=config.scan_unroll)
        g = _dist_residual(config, d, _predict(mats, d, u))
        mu_next = jnp.clip(mu + rho * g, 0.0, config.multiplier_max)
        rho_next = jnp.where(g > 1e-4, jnp.minimum(rho * config.rho_growth, config.rho_max), rho)
        return (u, mu_next, rho_next), (mu, rho)

    rho = jnp.full(mu.shape, config.rho_init, dtype)
    carry = (u, mu, rho)
    n_h = config.homotopy_rounds
    if n_h > 0 and config.homotopy_iterations not in (0, config.inner_iterations):
        # Opened rounds of their own length: a second scan (and a second copy of the body to compile).
        carry, _ = jax.lax.scan(functools.partial(round_, n_inner=config.homotopy_iterations), carry,
                                jnp.asarray(eps_schedule[:n_h], dtype))
        eps_schedule = eps_schedule[n_h:]
    carry, (mus, rhos) = jax.lax.scan(functools.partial(round_, n_inner=config.inner_iterations), carry,
                                      jnp.asarray(eps_schedule, dtype))
    u, mu = carry[0], carry[1]
    mu_last, rho_last = mus[-1], rhos[-1]
    # Metric of the last subproblem at the solution (for the stationarity diagnostic).
    _, _, metric = _gauss_newton(config, mats, d, u, mu_last, rho_last)
    return u, mu, mu_last, rho_last, metric


def solve(
    config: NMPCConfig,
    x0: jax.Array,
    u_rl: jax.Array,
    x_ref: jax.Array,
    path_xy: jax.Array,
    warm: WarmStart | None = None,
    weights: CostWeights | None = None,
) -> Solution:
    """Solve one NMPC instance with a fixed amount of work (jit / vmap / grad friendly).

    Args:
      config: static settings (hashable; pass as a static argument under jit).
      x0: (5,) tip state [mm, mm, mm/s, mm/s, rad].
      u_rl: (2,) intent [mm/s, rad/s].
      x_ref: (H + 1, 5) reference states (e.g. :func:`~endojax.control.kinematic.reference_trajectory`).
      path_xy: (M, 2) centreline polyline in mm for d_C.
      warm: a :func:`shift`-ed previous solution, or None / :func:`cold_start` for a cold start.
      weights: cost weights to use instead of the config's (e.g. to differentiate through them).

    Returns:
      :class:`Solution`.
    """
    h = config.horizon
    if x0.shape != (5,) or u_rl.shape != (2,) or x_ref.shape != (h + 1, 5):
        raise ValueError(
            f"solve expects x0 (5,), u_rl (2,), x_ref ({h + 1}, 5) for horizon {h}; got {x0.shape}, "
            f"{u_rl.shape}, {x_ref.shape}. Batch with jax.vmap (or solve_batch)."
        )
    kinematic._check_path(path_xy)
    dtype = jnp.result_type(x0, u_rl, x_ref, path_xy)
    w = cost_weights(config, dtype) if weights is None else weights
    mats = kinematic.rollout_matrices(h, config.dt_s, config.smoothing)
    lo = jnp.asarray(config.u_min, dtype)
    hi = jnp.asarray(config.u_max, dtype)
    kappa, eps = config.kappa_max_rad_mm, config.eps_mm_s
    d = _Data(
        x0=x0,
        u_rl=u_rl,
        x_ref=x_ref,
        seg=kinematic.polyline_segments(path_xy),
        sw=_state_weights(config, w),
        rw=(1.0 - w.lambda_mpc) * w.r,
        r=w.r,
    )
    d = d._replace(gram=_gram(config, mats, d.sw))
    r_metric = jnp.broadcast_to(w.r, (h, 2))

    warm = cold_start(config, dtype) if warm is None else warm
    u_first = jnp.where(warm.valid, warm.u, jnp.broadcast_to(u_rl, (h, 2)))
    mu0 = jnp.where(warm.valid, warm.multipliers, jnp.zeros((h - 1,), dtype))
    starts = [u_first]
    for name in config.starts:
        starts.append(_extra_start(config, name, x0, u_rl, x_ref))
    u0 = project(jnp.stack(starts), lo, hi, kappa, eps, r_metric)
    mu0 = jnp.broadcast_to(mu0, (len(starts), h - 1))

    runner = _run_newton if config.method == "newton" else _run
    run = jax.vmap(lambda uu, mm: runner(config, mats, d, uu, mm, lo, hi))
    u_all, mu_all, last_mu, last_rho, metric = run(u0, mu0)

    def evaluate(uu):
        comps = _predict(mats, d, uu)
        dist = jnp.sqrt(kinematic.sq_distance_to_segments(comps[0][2:], comps[1][2:], d.seg))
        return _cost(d, comps, uu), jnp.max(jnp.maximum(dist - config.d_max_mm, 0.0))

    j_all, viol_all = jax.vmap(evaluate)(u_all)
    # Keep the feasible start (to 1e-3 d_max) of lower cost, else the least violating one.
    feasible = viol_all <= 1e-3 * config.d_max_mm
    key = jnp.where(jnp.any(feasible), jnp.where(feasible, j_all, jnp.inf), viol_all)
    best = jnp.argmin(key)
    pick = lambda a: a[best]  # noqa: E731
    u, mu = pick(u_all), pick(mu_all)
    last_mu, last_rho, metric = pick(last_mu), pick(last_rho), pick(metric)

    x = kinematic.rollout_closed_form(x0, u, mats)
    # Stationarity of the final AL subproblem in its metric (unit step).
    grad = jax.grad(lambda uu: _al(config, mats, d, uu, last_mu, last_rho))(u)
    u_test = project(u - grad / metric, lo, hi, kappa, eps, metric)
    return Solution(
        u=u,
        x=x,
        cost=pick(j_all),
        multipliers=mu,
        grad_norm=jnp.sqrt(jnp.sum(metric * (u - u_test) ** 2)),
        d_violation_mm=pick(viol_all),
        box_violation=jnp.max(box_violation(u, lo, hi)),
        curvature_violation_rad_s=jnp.max(curvature_violation(u, kappa, eps)),
        start=best,
    )


def solve_batch(config, x0, u_rl, x_ref, path_xy, warm=None, weights=None) -> Solution:
    """:func:`solve` vmapped over a leading batch axis (B, ...) of the arrays; weights are shared."""
    if warm is None:
        warm = jax.vmap(lambda _: cold_start(config, x0.dtype))(jnp.arange(x0.shape[0]))
    return jax.vmap(lambda a, b, c, e, f: solve(config, a, b, c, e, f, weights))(x0, u_rl, x_ref, path_xy, warm)


__all__ = [
    "NMPCConfig",
    "default_config",
    "CostWeights",
    "cost_weights",
    "WarmStart",
    "cold_start",
    "Solution",
    "shift",
    "objective",
    "reference_controls",
    "solve",
    "solve_batch",
]
