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
* in each round ``inner_iterations`` projected Gauss-Newton iterations (:func:`_run_newton`, one
  flat ``lax.scan`` over all rounds): a closed-form Gauss-Newton model (:func:`_gauss_newton`, one
  product ``J^T [W J | e]``), a projected-gradient Cauchy point in the model's Gershgorin diagonal,
  a Newton step in the subspace left free by the control constraints active there (per step: free,
  along one edge, fixed; one Cholesky solve), and a parallel line search over a few step lengths
  (all candidates evaluated at once, the lowest AL value kept: monotone);
* control constraints exact at every iterate by projection
  (:func:`~endojax.control.projection.project_fused`, equal to ``project``, in the diagonal metric);
* eps homotopy (``homotopy_rounds``): the first rounds use a control set whose pinch at v = 0 is
  opened (see :func:`_homotopy_eps`), so v_k can change sign; the later rounds use the true set;
* multi-start (``starts``): from the intent (or the warm start), the centreline-following controls,
  u = 0, a retracting intent and the intent with v alternating in sign (turning on the spot) at once
  (vmapped; a single start is not vmapped). Each start keeps
  the feasible iterate of lowest cost it has seen; among the starts' final points, those iterates,
  braking (u = 0) and the final points scaled back towards braking (t u, ``fallback_scales``) the
  feasible one (d_C to 1e-3 d_max) of lowest cost is kept. The problem is non-convex (heading, the
  two-sided control set, the tube), and these starts reach different local minima;
* near the wall (no final point feasible): ``polish_iterations`` feasible-descent iterations from
  the kept point, so that the plan still depends on lambda and the intent where braking or a
  scaled-back point won; infeasible starts (no candidate meets d_max): the selection and polish use
  the braking tube max(d_max, d_C of braking) instead (see :func:`solve`);
* warm start: :func:`shift` drops the executed u_0 and shifts controls and multipliers.

Two named settings (:func:`named_config`): ``NMPCConfig.accurate()`` (the default: 5 starts x 64
iterations, for cold solves) and ``NMPCConfig.fast()`` (1 start x 15 iterations, for consecutive
warm-started solves along a rollout). The code is written for few XLA ops (see the projected
Newton section below): on CPU a solve of this size costs about a kernel launch per op.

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
from endojax.control.projection import box_violation, curvature_violation, project, project_fused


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
    # How fast `refine`'s reference advances: "fixed" (always v_ref_mm_s: the method) or "intent" (at the
    # intent's insertion speed clipped to [0, v_ref_mm_s], so a policy that stops, e.g. to turn the J at an
    # ostium, is not pulled forward by the reference; docs/experiments.md, sessions 27-28).
    v_ref_mode: str = "fixed"
    # The reference heading in `refine`: "path" (the path tangent: the method) or "intent" (the tip heading turned
    # by the intent's own rotation, theta_0 + g omega_RL k dt, so the heading cost does not fight a policy that
    # turns the J at an ostium; in one LSA episode the path heading halved such a turn at lambda 0.4, session 29).
    heading_ref_mode: str = "path"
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
    # Extra starts besides the intent / warm start. "alternate" (session 14): the cold p95 gap to IPOPT on the
    # 2-core AMD EPYC went from 7.1e-2 to 3.3e-2 (94.5% -> 95.0% of instances within 5%), ~1.3x the time.
    starts: tuple = ("reference", "still", "retract", "alternate")
    homotopy_rounds: int = 3
    homotopy_iterations: int = 0  # iterations in each opened round (0: inner_iterations, one scan)
    scan_unroll: int = 1
    method: str = "newton"  # "newton" (projected Gauss-Newton) or "fista"
    line_search: tuple = (1.0, 0.5, 0.25, 0.1, 0.03)  # Newton step factors tried at once
    # Final points scaled back towards braking (t u) among the selection's candidates (see solve).
    fallback_scales: tuple = (0.7, 0.5, 0.35, 0.25, 0.17, 0.1, 0.05)
    polish_iterations: int = 3  # feasible-descent iterations from the kept point (see solve)
    gradient_steps: tuple = (0.1, 0.01)  # shorter projected-gradient steps tried alongside
    near_rho: float = 10.0  # penalty curvature counted for inactive but near d_C terms
    damping: float = 1e-4  # Levenberg term on the Gauss-Newton diagonal (relative)
    keep_starts: int = 0  # > 0: only this many starts (the best) continue after the homotopy rounds
    # The Newton system: "cholesky", "lu" (jnp.linalg.solve) or "cg" (cg_iterations of Jacobi-preconditioned
    # conjugate gradients: batched products only, no factorisation; an inexact step, for GPUs, docs/nmpc.md).
    linear_solve: str = "cholesky"
    cg_iterations: int = 12
    # The Gauss-Newton model J^T W J: "jacobian" (form J, one product) or "structured" (P^T diag(w) P in the
    # (v cos, v sin) coordinates, then the chain rule: a quarter of the flops, more kernels). On the 2-core Xeon
    # "structured" was 10-13% slower (session 20); on an H100 the Jacobian's products are ~40% of a 4096-solve
    # step (session 21's kernel trace), so it is there to be measured on GPUs (docs/nmpc.md).
    gauss_newton: str = "jacobian"
    # The model's start state in `refine`: "tip" (the tip state as given: the method) or "lumen" (heading and
    # velocity along the centreline at the tip, kinematic.lumen_aligned_state); `solve` takes x0 as given.
    tip_heading: str = "tip"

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
        if self.v_ref_mode not in ("fixed", "intent"):
            bad("v_ref_mode", self.v_ref_mode, 'need "fixed" or "intent"')
        if self.heading_ref_mode not in ("path", "intent"):
            bad("heading_ref_mode", self.heading_ref_mode, 'need "path" or "intent"')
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
        if int(self.polish_iterations) < 0:
            bad("polish_iterations", self.polish_iterations, "need an integer >= 0")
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
        if self.tip_heading not in ("tip", "lumen"):
            bad("tip_heading", self.tip_heading, "choose 'tip' or 'lumen'")
        if self.linear_solve not in ("cholesky", "lu", "cg"):
            bad("linear_solve", self.linear_solve, "choose 'cholesky', 'lu' or 'cg'")
        if self.gauss_newton not in ("jacobian", "structured"):
            bad("gauss_newton", self.gauss_newton, "choose 'jacobian' or 'structured'")
        if int(self.cg_iterations) < 1:
            bad("cg_iterations", self.cg_iterations, "need an integer >= 1")
        if self.method not in ("newton", "fista"):
            bad("method", self.method, "choose 'newton' or 'fista'")
        if not all(0.0 < t < 1.0 for t in self.fallback_scales):
            bad("fallback_scales", self.fallback_scales, "need factors in (0, 1)")
        if not self.line_search or not all(t > 0 for t in self.line_search):
            bad("line_search", self.line_search, "need positive step factors")
        if not self.step_growth >= 1.0:
            bad("step_growth", self.step_growth, "need a factor >= 1")

    def replace(self, **changes) -> "NMPCConfig":
        return dataclasses.replace(self, **changes)

    @classmethod
    def accurate(cls, **overrides) -> "NMPCConfig":
        """The default solver settings: cold solves at the IPOPT comparison's quality (5 starts x 64
        iterations; see docs/nmpc.md for the measured quality and time)."""
        return cls(**overrides)

    @classmethod
    def fast(cls, **overrides) -> "NMPCConfig":
        """Settings for a receding-horizon rollout, where each solve is warm-started from the shifted
        previous one (:func:`shift`): one start and few iterations (``FAST_SETTINGS``). Cold solves
        with it are much worse than with :meth:`accurate` (docs/nmpc.md has both measured)."""
        return cls(**{**FAST_SETTINGS, **overrides})

    @property
    def u_min(self) -> np.ndarray:
        """(2,) lower control bounds [mm/s, rad/s]."""
        return np.array([self.v_min_mm_s, self.omega_min_rad_s])

    @property
    def u_max(self) -> np.ndarray:
        """(2,) upper control bounds [mm/s, rad/s]."""
        return np.array([self.v_max_mm_s, self.omega_max_rad_s])


# Solver settings of NMPCConfig.fast() (the problem fields keep their defaults).
# polish_iterations=1: the feasible polish costs ~0.2 ms per iteration of a batch-1 fast solve on the
# 2-core Xeon (under vmap both lax.cond branches run); one keeps a cold fast solve near the wall from
# braking at lambda = 1 (docs/nmpc.md).
# inner_iterations=3 (15 iterations): warm-sequence p95 gap 3.3% against 5.9% with 2 (10 iterations), for
# about 25% more time per solve (A/B in one bench_nmpc run, 2-core Xeon, 2026-12-13; docs/nmpc.md).
FAST_SETTINGS = dict(starts=(), homotopy_rounds=0, outer_iterations=5, inner_iterations=3, polish_iterations=1)


def default_config(**overrides) -> NMPCConfig:
    """The default :class:`NMPCConfig`, with optional field overrides."""
    return NMPCConfig(**overrides)


CONFIG_NAMES = ("accurate", "fast")


def compiler_options(backend: str | None = None) -> dict:
    """XLA options for ``jax.jit(..., compiler_options=...)`` of a solve: on CPU, no XNNPACK ("ynn")
    fusions (its kernels for these tiny products cost more per call than XLA's own: about 15-20% of a
    fast solve measured on the 2-core Xeon); nothing elsewhere. Optional: the same computation (up to
    float rounding)."""
    backend = backend or jax.default_backend()
    return {"xla_cpu_experimental_ynn_fusion_type": ""} if backend == "cpu" else {}


def named_config(name: str, **overrides) -> NMPCConfig:
    """``"accurate"`` (:meth:`NMPCConfig.accurate`, the default) or ``"fast"`` (:meth:`NMPCConfig.fast`)."""
    if name not in CONFIG_NAMES:
        raise ValueError(f"named_config: unknown configuration {name!r}; choose from {CONFIG_NAMES}")
    return getattr(NMPCConfig, name)(**overrides)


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
    start: () index of the start kept (0 intent / warm start, then the ``starts`` in order; len(starts)
    + 1 for braking, u = 0; len(starts) + 2 for a start's final point scaled back towards braking,
    kept where it is feasible and the final points are not, see :func:`solve`).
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


@kinematic.full_precision
def objective(config: NMPCConfig, u, x0, u_rl, x_ref, weights: CostWeights | None = None, heading_gain=1.0):
    """The NMPC objective J(u) (no constraint terms) and the predicted states.

    Args:
      u: (H, 2) controls; x0: (5,); u_rl: (2,); x_ref: (H + 1, 5); heading_gain: () g of the
        model (:mod:`~endojax.control.kinematic`; 1 is the method's model).

    Returns:
      (J (), x (H + 1, 5)).
    """
    w = cost_weights(config, u.dtype) if weights is None else weights
    mats = kinematic.rollout_matrices(config.horizon, config.dt_s, config.smoothing)
    x = kinematic.rollout_closed_form(x0, u, mats, heading_gain)
    err = x[1:] - x_ref[1:]
    j = jnp.sum(_state_weights(config, w) * err**2) + (1.0 - w.lambda_mpc) * jnp.sum(w.r * (u - u_rl) ** 2)
    return j, x


def reference_controls(config: NMPCConfig, x0: jax.Array, x_ref: jax.Array, heading_gain=1.0) -> jax.Array:
    """(H, 2) controls that follow the reference: its speed, and the turn rate of its heading
    (divided by the heading gain g; 0 where |g| < 1e-3, as rotation then barely turns the heading).

    Used as the second start of the multi-start (projected onto the admissible set by the solver).
    """
    speed = jnp.sqrt(jnp.sum(x_ref[:-1, 2:4] ** 2, axis=-1))
    heading = jnp.concatenate([x0[4:5], x_ref[1:, 4]])
    g = jnp.asarray(heading_gain, x_ref.dtype)
    weak = jnp.abs(g) < 1e-3
    omega = jnp.where(weak, 0.0, jnp.diff(heading) / (config.dt_s * jnp.where(weak, 1.0, g)))
    return jnp.stack([speed, omega], axis=-1)


START_NAMES = ("reference", "still", "retract", "alternate")


def _extra_start(config: NMPCConfig, name: str, x0, u_rl, x_ref, heading_gain=1.0) -> jax.Array:
    """(H, 2) an extra initial guess: "reference" (centreline-following controls, see
    :func:`reference_controls`), "still" (u = 0: either sign of v is one step away), "retract" (the
    intent with v reversed on the first half of the horizon) or "alternate" (the intent with v reversed
    on every other step: turning on the spot, where the tube allows no net travel)."""
    h = config.horizon
    if name == "reference":
        return reference_controls(config, x0, x_ref, heading_gain)
    if name == "still":
        return jnp.zeros((h, 2), x0.dtype)
    if name == "retract":
        u = jnp.broadcast_to(u_rl, (h, 2))
        sign = jnp.where(jnp.arange(h) < h // 2, -1.0, 1.0).astype(x0.dtype)
        return u.at[:, 0].multiply(sign)
    if name == "alternate":
        u = jnp.broadcast_to(u_rl, (h, 2))
        return u.at[:, 0].multiply(jnp.where(jnp.arange(h) % 2 == 0, 1.0, -1.0).astype(x0.dtype))
    raise ValueError(f"NMPCConfig.starts: unknown start {name!r}; choose from {START_NAMES}")


class _Data(NamedTuple):
    x0: jax.Array
    u_rl: jax.Array
    x_ref: jax.Array
    seg: kinematic.Segments
    sw: jax.Array  # (H, 5) state weights
    rw: jax.Array  # (2,) (1 - lambda) r
    r: jax.Array  # (2,) r: the metric of the projected intent
    dm: jax.Array  # (H - 1,) the AL's aim (1 - d_backoff) d_max at x_2..x_H
    gain: jax.Array  # () heading gain g: theta_{k+1} = theta_k + g omega_k dt


def _predict(mats, d: _Data, u):
    return kinematic.rollout_components(d.x0, u[:, 0], d.gain * u[:, 1], mats)


def _cost(d: _Data, comps, u):
    j = jnp.sum(d.rw * (u - d.u_rl) ** 2)
    for i in range(5):
        j = j + jnp.sum(d.sw[:, i] * (comps[i][1:] - d.x_ref[1:, i]) ** 2)
    return j


def _dist_residual(config: NMPCConfig, d: _Data, comps):
    """(H - 1,) g_k for x_2 .. x_H (see the module docstring); g <= 0 iff d_C <= d_max."""
    d2 = kinematic.sq_distance_to_segments(comps[0][2:], comps[1][2:], d.seg)
    return _g_of_d2(d2, d.dm)


def _G_FEASIBLE(config):
    """g at d_C = d_max (feasible for the final check) as a float."""
    dm = config.d_max_mm * (1.0 - config.d_backoff)
    delta2 = 0.25 * dm * dm
    return float((np.sqrt(config.d_max_mm**2 + delta2) - np.sqrt(dm * dm + delta2)) / dm)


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
    dm2 = d.dm**2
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
    h, dtype = config.horizon, speed.dtype
    dt = config.dt_s * jnp.abs(d.gain)  # omega enters the heading as g omega
    pos = jnp.asarray(mats.position[1:], dtype)  # (H, H) [k, j] for states x_1..x_H
    vel = jnp.asarray(mats.velocity[1:], dtype)
    idx = np.arange(h)
    later = jnp.asarray(idx[:, None] > idx[None, :], dtype)  # [j, a] = j > a
    head = config.dt_s * (idx[None, :] < idx[:, None] + 1)  # [k, a] = dt [a < k], k = 1..H
    head_w = jnp.asarray(head * head.sum(axis=1, keepdims=True), dtype) * d.gain**2  # head[k, a] sum_b head[k, b]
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
#
# Written for few XLA ops: on XLA:CPU a solve of this size costs about 0.3-0.6 us per kernel (thunk)
# whatever it computes, so the time is the op count. The rollout of a batch of candidates is two
# matrix products, the Jacobian is built from a handful of elementwise products and one product
# with a constant triangle, the Gauss-Newton model is one product J^T [W J | e], and distances to
# the centreline are one fused table over all segments (a one-hot nearest segment, no gather).


class _Consts(NamedTuple):
    """Constant (numpy) matrices of the lean rollout and Jacobian for a horizon H."""

    heading_t: np.ndarray  # (H, H + 1): theta = theta_0 + omega @ heading_t
    pv_t: np.ndarray  # (H, 2 (H + 1)): [c] @ pv_t = [position @ c, velocity @ c]
    decay: np.ndarray  # (H + 1,)
    drift: np.ndarray  # (H + 1,)
    # The Jacobian's constants, its columns in the controls' flat order [v_0, omega_0, v_1, ...] (2H):
    pv1: np.ndarray  # (2H, H) position rows of x_1..x_H, then velocity rows
    even: np.ndarray  # (H, 2H) [j, 2j] = 1: selects v_j
    later_odd: np.ndarray  # (H, 2H) [j, 2a + 1] = j > a: theta_j's dependence on omega_a (times g dt)
    head1_odd: np.ndarray  # (H, 2H) heading rows of x_1..x_H in the omega columns
    # The structured model's (gauss_newton="structured"):
    lower: np.ndarray  # (H, H) [j, a] = j > a
    head1: np.ndarray  # (H, H) heading rows of x_1..x_H
    lower_head1_t: np.ndarray  # (H, 2H) [lower^T | head1^T]


@functools.lru_cache(maxsize=None)
def _consts(horizon: int, dt_s: float, smoothing: float) -> _Consts:
    m = kinematic.rollout_matrices(horizon, dt_s, smoothing)
    idx = np.arange(horizon)
    lower = (idx[:, None] > idx[None, :]).astype(np.float64)
    return _Consts(
        heading_t=m.heading.T.copy(),
        pv_t=np.concatenate([m.position.T, m.velocity.T], axis=1),
        decay=m.decay,
        drift=m.drift,
        pv1=np.concatenate([m.position[1:], m.velocity[1:]], axis=0),
        even=_in_columns(np.eye(horizon), 0),
        later_odd=_in_columns(lower, 1),
        head1_odd=_in_columns(m.heading[1:], 1),
        lower=lower,
        head1=m.heading[1:].copy(),
        lower_head1_t=np.concatenate([lower.T, m.heading[1:].T], axis=1),
    )


def _in_columns(a: np.ndarray, offset: int) -> np.ndarray:
    """(n, H) -> (n, 2H) with a's columns at 2j + offset (0: the v columns, 1: omega), zeros elsewhere."""
    out = np.zeros((a.shape[0], 2 * a.shape[1]))
    out[:, offset::2] = a
    return out


def _rollout_many(k: _Consts, x0, v, w, gain):
    """Closed-form rollout of C control sequences v, w (C, H) -> five (C, H + 1) arrays (two products);
    gain: () the heading gain g."""
    dtype = v.dtype
    c = v.shape[0]
    n = k.decay.shape[0]
    theta = x0[4] + gain * (w @ jnp.asarray(k.heading_t, dtype))
    cx = v * jnp.cos(theta[:, :-1])
    cy = v * jnp.sin(theta[:, :-1])
    pv = jnp.concatenate([cx, cy], axis=0) @ jnp.asarray(k.pv_t, dtype)  # (2C, 2 (H + 1))
    decay, drift = jnp.asarray(k.decay, dtype), jnp.asarray(k.drift, dtype)
    px = x0[0] + drift * x0[2] + pv[:c, :n]
    py = x0[1] + drift * x0[3] + pv[c:, :n]
    vx = decay * x0[2] + pv[:c, n:]
    vy = decay * x0[3] + pv[c:, n:]
    return px, py, vx, vy, theta


def _segment_table(px, py, seg: kinematic.Segments):
    """Squared distances d2 and offsets dx, dy from points (...,) to the nearest point of every segment, each
    (..., M - 1) in mm^2 and mm."""
    apx = px[..., None] - seg.ax
    apy = py[..., None] - seg.ay
    t = jnp.clip((apx * seg.ex + apy * seg.ey) * seg.inv_len2, 0.0, 1.0)
    dx = apx - t * seg.ex
    dy = apy - t * seg.ey
    d2 = dx * dx + dy * dy
    return d2, dx, dy


# Paths of up to this many segments get the unrolled minimum below; longer ones the (..., M - 1) table.
# Session 28, 2-core AMD EPYC, the env's 128-point paths (the experiments' refine, 16 lanes): unrolled 16.0 s
# trace + 13.9 s compile, 30.4 ms a call; table 6.1 s + 5.4 s, 36.6 ms (the same u0). Below 32 segments
# (bench_nmpc's paths, the tests') the unrolled form is kept.
_UNROLL_SEGMENTS_MAX = 32


def _min_sq_distance(px, py, seg: kinematic.Segments):
    """d_C^2 (...,) of points (...,): a running minimum over the segments, unrolled for short paths.

    One fused loop kernel of the output's size: a (..., M - 1) table, then a reduction, is a large
    array that XLA:CPU splits over threads (slow on a busy machine) and reduces in a separate kernel.
    But the unrolled form's program grows with M (about 100 operations a segment, at every call site),
    so long paths take the table (``_UNROLL_SEGMENTS_MAX``).
    """
    if seg.ax.shape[0] > _UNROLL_SEGMENTS_MAX:
        return jnp.min(_segment_table(px, py, seg)[0], axis=-1)
    best = None
    for j in range(seg.ax.shape[0]):
        apx = px - seg.ax[j]
        apy = py - seg.ay[j]
        t = jnp.clip((apx * seg.ex[j] + apy * seg.ey[j]) * seg.inv_len2[j], 0.0, 1.0)
        dx = apx - t * seg.ex[j]
        dy = apy - t * seg.ey[j]
        d2 = dx * dx + dy * dy
        best = d2 if best is None else jnp.minimum(best, d2)
    return best


def _g_of_d2(d2, dm):
    """g of squared distances d2 (..., H - 1) for the per-step aims dm (H - 1,) (module docstring)."""
    delta2 = 0.25 * dm * dm
    return (jnp.sqrt(d2 + delta2) - jnp.sqrt(dm * dm + delta2)) / dm


def _al_many(config, k: _Consts, d: _Data, u, mu, rho):
    """AL values (C,), d_C residuals g (C, H - 1), costs J (C,) and rollouts (:func:`_rollout_many`: five
    (C, H + 1) arrays) of candidates u (C, H, 2)."""
    comps = _rollout_many(k, d.x0, u[..., 0], u[..., 1], d.gain)
    j = jnp.sum(d.rw * (u - d.u_rl) ** 2, axis=(1, 2))
    for i in range(5):
        j = j + jnp.sum(d.sw[:, i] * (comps[i][:, 1:] - d.x_ref[1:, i]) ** 2, axis=1)
    g = _g_of_d2(_min_sq_distance(comps[0][:, 2:], comps[1][:, 2:], d.seg), d.dm)
    al = j + jnp.sum((jnp.maximum(mu + rho * g, 0.0) ** 2 - mu * mu) / (2.0 * rho), axis=1)
    return al, g, j, comps


def _gauss_newton(config, mats, d: _Data, u, mu, rho, rollout=None):
    """Gauss-Newton model of the AL function at u (H, 2): (grad (2H,), hess (2H, 2H), metric (H, 2)).

    ``rollout``: the five (H + 1,) state arrays at u if known (the kept line-search candidate's; saves
    recomputing them), else computed here.

    Controls are flattened as [v_0, omega_0, v_1, ...]. With c_j = v_j cos(theta_j), s_j = v_j
    sin(theta_j), the x rows of the rollout are P c and the y rows P s (P the position or velocity
    rows); d c_j / d v_j = cos(theta_j), d c_j / d omega_a = -g dt s_j [j > a], and likewise for s
    with sin and +c. So the x rows' Jacobian is P C_x with C_x = diag(cos) E + g dt diag(-s) L (E, L
    constants placing v_j and [j > a] in the flat control columns), the y rows' P C_y: one product
    for all four position and velocity components, built in the flat column order (no interleaving
    copy). The theta rows are constant (g times the heading rows). The rows of all five state
    components (weights 2 w) and of the d_C terms (g_k depends on p_k only: (dg/dx_k) J_x[k] +
    (dg/dy_k) J_y[k]) form one Jacobian J, and the model is one product ``J^T [W J | e]``:
    ``rho grad g grad g^T`` where the AL term is active and, with the penalty capped at
    ``near_rho``, where it is near (d_C >= d_max / 2), so that the model sees the wall before the tip
    reaches it; plus 2 (1 - lambda) R on the diagonal and a relative Levenberg damping. ``metric``:
    absolute row sums of the (damped) Hessian, a diagonal majorant (Gershgorin) for the
    projected-gradient (Cauchy) step. ``mats`` is unused (kept for the call form).
    """
    del mats
    h, dt = config.horizon, config.dt_s
    dtype = u.dtype
    k = _consts(h, config.dt_s, config.smoothing)
    v = u[:, 0]
    comps = [a[0] for a in _rollout_many(k, d.x0, v[None], u[None, :, 1], d.gain)] if rollout is None else list(rollout)
    cos, sin = jnp.cos(comps[4][:-1]), jnp.sin(comps[4][:-1])
    gdt = dt * d.gain
    # d_C rows at x_2..x_H: gradient of g in p at the nearest point of the centreline (envelope).
    d2, dx, dy = _segment_table(comps[0][2:], comps[1][2:], d.seg)
    first = jnp.arange(d2.shape[-1]) == jnp.argmin(d2, axis=-1)[:, None]  # one-hot, not a gather
    d2m = jnp.min(d2, axis=-1)
    dm = d.dm
    scale = 1.0 / (dm * jnp.sqrt(d2m + 0.25 * dm * dm))
    ngx = scale * jnp.sum(jnp.where(first, dx, 0.0), axis=-1)
    ngy = scale * jnp.sum(jnp.where(first, dy, 0.0), axis=-1)
    g = _g_of_d2(d2m, dm)
    z = mu + rho * g
    active = z > 0
    near = active | (g >= _G_NEAR)
    wn = jnp.where(near, jnp.where(active, rho, jnp.minimum(rho, config.near_rho)), 0.0)
    ez = jnp.where(active, z, 0.0)
    err = [comps[i][1:] - d.x_ref[1:, i] for i in range(5)]  # (H,) each: px, py, vx, vy, theta
    sw2 = 2.0 * d.sw  # (H, 5)
    rdiag = jnp.broadcast_to(2.0 * d.rw, (h, 2)).reshape(-1)
    eye = jnp.eye(2 * h, dtype=dtype)
    if config.gauss_newton == "jacobian":
        # (2 [x, y], H, 2H): C_x = diag(cos) E - g dt diag(v sin) L, C_y = diag(sin) E + g dt diag(v cos) L.
        col = jnp.stack([cos, sin])[:, :, None] * jnp.asarray(k.even, dtype) + (
            gdt * v * jnp.stack([-sin, cos]))[:, :, None] * jnp.asarray(k.later_odd, dtype)
        jxy = jnp.einsum("ri,bic->brc", jnp.asarray(k.pv1, dtype), col)  # (2, 2H, 2H)
        jg = ngx[:, None] * jxy[0, 1:h] + ngy[:, None] * jxy[1, 1:h]  # (H - 1, 2H)
        # Rows x, vx, y, vy (jxy's order), theta, d_C.
        jac = jnp.concatenate([jxy.reshape(4 * h, 2 * h), d.gain * jnp.asarray(k.head1_odd, dtype), jg], axis=0)
        order = (0, 2, 1, 3, 4)
        wvec = jnp.concatenate([jnp.stack([sw2[:, i] for i in order]).reshape(-1), wn])
        evec = jnp.concatenate([jnp.stack([sw2[:, i] * err[i] for i in order]).reshape(-1), ez])
        both = jac.T @ jnp.concatenate([wvec[:, None] * jac, evec[:, None]], axis=1)  # (2H, 2H + 1)
        hess0, grad0 = both[:, :-1], both[:, -1]
        diag = jnp.sum(wvec[:, None] * jac * jac, axis=0) + rdiag  # the diagonal, without a gather
    else:
        hess0, grad0 = _structured_model(k, d, v, cos, sin, gdt, ngx, ngy, wn, ez, err, sw2, dtype)
        diag = jnp.sum(hess0 * eye, axis=1) + rdiag
    grad = grad0 + rdiag * (u - d.u_rl).reshape(-1)
    hess = hess0 + eye * (rdiag + config.damping * diag + 1e-9 * jnp.max(diag) + 1e-12)
    metric = jnp.sum(jnp.abs(hess), axis=1).reshape(h, 2)
    return grad, hess, metric


def _structured_model(k: _Consts, d: _Data, v, cos, sin, gdt, ngx, ngy, wn, ez, err, sw2, dtype):
    """`_gauss_newton`'s J^T W J (2H, 2H) and J^T W e (2H,) without forming J (gauss_newton="structured").

    In c_j = v_j cos(theta_j), s_j = v_j sin(theta_j) every position and velocity row of x_1..x_H is
    a row of the constant (2H, H) matrix P (pv1) applied to c or s, and a d_C row is
    (dg/dx_k) P_k c + (dg/dy_k) P_k s. So the model of these rows in (c, s) is the three (H, H)
    matrices M_ab = P^T diag(w_ab) P (one product, with the gradient's two columns appended). The
    chain rule to (v, omega) is diagonal in v (d c_j / d v_j = cos theta_j, d s_j / d v_j =
    sin theta_j) and the constant lower triangle L ([j > a]) in omega (d c_j / d omega_a = -g dt s_j,
    d s_j / d omega_a = g dt c_j for j > a): elementwise scalings and two (H, H)-sized products. The
    theta rows are constant (g times the heading rows).
    """
    h = v.shape[0]

    def on_p(a):  # (H - 1,) values at x_2..x_H -> P's (2H,) rows (positions x_1..x_H, then velocities)
        return jnp.concatenate([jnp.zeros((1,), dtype), a, jnp.zeros((h,), dtype)])

    w_cc = jnp.concatenate([sw2[:, 0], sw2[:, 2]]) + on_p(wn * ngx * ngx)
    w_ss = jnp.concatenate([sw2[:, 1], sw2[:, 3]]) + on_p(wn * ngy * ngy)
    w_cs = on_p(wn * ngx * ngy)
    e_c = jnp.concatenate([sw2[:, 0] * err[0], sw2[:, 2] * err[2]]) + on_p(ez * ngx)
    e_s = jnp.concatenate([sw2[:, 1] * err[1], sw2[:, 3] * err[3]]) + on_p(ez * ngy)
    pv1 = jnp.asarray(k.pv1, dtype)
    rhs = jnp.concatenate([w_cc[:, None] * pv1, w_ss[:, None] * pv1, w_cs[:, None] * pv1, e_c[:, None],
                           e_s[:, None]], axis=1)
    m = jnp.asarray(k.pv1.T, dtype) @ rhs  # (H, 3H + 2)
    m_cc, m_ss, m_cs, g_c, g_s = m[:, :h], m[:, h:2 * h], m[:, 2 * h:3 * h], m[:, 3 * h], m[:, 3 * h + 1]
    m_sc = m_cs.T
    s1, s2 = -gdt * v * sin, gdt * v * cos  # d (c, s) / d theta, times g dt

    def both_sides(a1, a2, b1, b2):  # sum_ab diag(a_a) M_ab diag(b_b)
        return a1[:, None] * (m_cc * b1 + m_cs * b2) + a2[:, None] * (m_sc * b1 + m_ss * b2)

    kn = jnp.concatenate([both_sides(cos, sin, s1, s2), both_sides(s1, s2, s1, s2)], axis=0) @ jnp.asarray(
        k.lower, dtype)  # (2H, H)
    w_th = sw2[:, 4]
    lower_part = jnp.concatenate([kn[h:], (s1 * g_c + s2 * g_s)[:, None]], axis=1)
    head_part = d.gain * w_th[:, None] * jnp.concatenate([d.gain * jnp.asarray(k.head1, dtype), err[4][:, None]],
                                                           axis=1)
    ww = jnp.asarray(k.lower_head1_t, dtype) @ jnp.concatenate([lower_part, head_part], axis=0)  # (H, H + 1)
    hvv, hvw, hww = both_sides(cos, sin, cos, sin), kn[:h], ww[:, :h]
    grad = jnp.stack([cos * g_c + sin * g_s, ww[:, h]], axis=-1).reshape(-1)
    # Interleaved as the controls: hess[2i + p, 2j + q] = block_pq[i, j].
    hess = jnp.stack([jnp.stack([hvv, hvw], -1), jnp.stack([hvw.T, hww], -1)], 1).reshape(2 * h, 2 * h)
    return hess, grad


def _active_projector(config, u, eps, lo, hi):
    """(H, 2, 2) projector onto the directions along which u (H, 2) can move without leaving S.

    Per step: the identity inside, I - n n^T on one active edge (unit normal n), 0 at a vertex.
    Edges: the v and omega box and the two curvature lines |omega| = kappa (|v| + eps); v = 0 is not
    an edge of the union. At v = 0 on a curvature line the step is treated as a vertex. Written edge
    by edge on (H,) arrays (one fused kernel rather than (H, 6) stacks).
    """
    v, w = u[:, 0], u[:, 1]
    kappa = config.kappa_max_rad_mm
    tol_v, tol_w = 1e-5 * (hi[0] - lo[0]), 1e-5 * (hi[1] - lo[1])
    lim = kappa * (jnp.abs(v) + eps)
    sgn = jnp.sign(v)
    one, zero = jnp.ones_like(v), jnp.zeros_like(v)
    c_norm = float(1.0 / np.sqrt(1.0 + kappa * kappa))
    # Activity and outward unit normals of the six edges (a curvature normal is (-kappa sgn v, +-1)
    # normalised; at v = 0 it is (0, +-1) scaled by c_norm, only its direction matters below).
    act = [v >= hi[0] - tol_v, v <= lo[0] + tol_v, w >= hi[1] - tol_w, w <= lo[1] + tol_w,
           w >= lim - tol_w, w <= -lim + tol_w]
    curv_v = -kappa * sgn * c_norm
    nv = [one, -one, zero, zero, curv_v, curv_v]
    nw = [zero, zero, one, -one, one * c_norm, -one * c_norm]
    # The first active edge's normal (as an argmax over the edges in order).
    n1v, n1w, found = zero, zero, jnp.zeros_like(v, dtype=bool)
    for i in range(6):
        take = act[i] & ~found
        n1v = jnp.where(take, nv[i], n1v)
        n1w = jnp.where(take, nw[i], n1w)
        found = found | act[i]
    # Renormalise (the curvature normal at v = 0 is not a unit vector above).
    norm = jnp.sqrt(n1v * n1v + n1w * n1w)
    n1v = jnp.where(found, n1v / jnp.where(found, norm, 1.0), 0.0)
    n1w = jnp.where(found, n1w / jnp.where(found, norm, 1.0), 0.0)
    # A vertex when two active normals point in different directions (parallel ones, like both
    # omega bounds of a zero-width box, fix one direction only); the pinch at v = 0 counts as one.
    vertex = (v == 0.0) & (act[4] | act[5])
    for i in range(6):
        cross = jnp.abs(n1v * nw[i] - n1w * nv[i])
        vertex = vertex | (act[i] & (cross > 1e-6 * jnp.sqrt(nv[i] * nv[i] + nw[i] * nw[i])))
    keep = jnp.where(vertex, 0.0, 1.0)
    p_vv = keep * (1.0 - n1v * n1v)
    p_vw = keep * (-n1v * n1w)
    p_ww = keep * (1.0 - n1w * n1w)
    return jnp.stack([jnp.stack([p_vv, p_vw], -1), jnp.stack([p_vw, p_ww], -1)], -2)


def _conjugate_gradients(a: jax.Array, b: jax.Array, iterations: int) -> jax.Array:
    """x ~ a^-1 b for a symmetric positive definite (n, n) a and (n,) b: `iterations` of conjugate gradients from
    x = 0, preconditioned by diag(a). Unrolled (few, small products; jax.scipy.sparse.linalg.cg would be a while
    loop with a tolerance test, where the solver wants fixed work); an exhausted residual stops the updates."""
    dinv = 1.0 / jnp.diagonal(a)
    x = jnp.zeros_like(b)
    r = b
    z = dinv * r
    p = z
    rz = r @ z
    tiny = jnp.finfo(b.dtype).tiny
    for _ in range(iterations):
        ap = a @ p
        pap = p @ ap
        alpha = jnp.where(pap > tiny, rz / jnp.maximum(pap, tiny), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        z = dinv * r
        rz_next = r @ z
        p = z + jnp.where(rz > tiny, rz_next / jnp.maximum(rz, tiny), 0.0) * p
        rz = rz_next
    return x


def _newton_step(config, k: _Consts, d: _Data, u, mu, rho, eps, lo, hi, g_limit=None, rollout=None):
    """One projected Gauss-Newton iteration (see :func:`_run_newton`).

    ``g_limit`` (H - 1,): the polish of :func:`solve`; the candidates with some g_k above it (other
    than the current point) are rejected and the kept one is the candidate of lowest cost J among
    the rest (monotone feasible descent from a feasible point).

    ``rollout``: u's five (H + 1,) state arrays if known (see :func:`_gauss_newton`).

    Returns (u_next, g_next (H - 1,) d_C residuals and j_next () cost at u_next, stat (), rollout_next):
    ``stat`` is the D-norm of the projected-gradient (Cauchy) step at u, 0 at a stationary point of the
    AL subproblem; ``rollout_next`` u_next's five (H + 1,) state arrays.
    """
    dtype = u.dtype
    h = config.horizon
    kappa = config.kappa_max_rad_mm
    ts = jnp.asarray(config.line_search, dtype)
    gs = jnp.asarray(config.gradient_steps, dtype)
    grad, hess, metric = _gauss_newton(config, None, d, u, mu, rho, rollout)
    g2 = grad.reshape(h, 2)
    u_c = project_fused(u - g2 / metric, lo, hi, kappa, eps, metric)
    s_c = (u_c - u).reshape(-1)
    stat = jnp.sqrt(jnp.sum(metric * (u_c - u) ** 2))
    proj = _active_projector(config, u_c, eps, lo, hi)  # (H, 2, 2)
    g_c = grad + hess @ s_c
    # P H P + (I - P) with P block-diagonal (2 x 2 blocks), as dense products (no slower on XLA:CPU
    # than the elementwise block form, and cheaper than a block einsum); symmetric positive definite
    # (H is damped), so a Cholesky solve.
    p_big = jnp.einsum("kab,km->kamb", proj, jnp.eye(h, dtype=dtype)).reshape(2 * h, 2 * h)
    a = p_big @ hess @ p_big + (jnp.eye(2 * h, dtype=dtype) - p_big)
    rhs = -(p_big @ g_c)
    if config.linear_solve == "cholesky":
        # a is symmetric up to rounding and the factorisation reads its lower triangle: no symmetrising
        # pass (jnp.linalg.cholesky forms (a + a^T) / 2 first, one more kernel per iteration).
        step = jax.scipy.linalg.cho_solve((jax.lax.linalg.cholesky(a, symmetrize_input=False), True), rhs).reshape(h, 2)
    elif config.linear_solve == "cg":
        step = _conjugate_gradients(a, rhs, int(config.cg_iterations)).reshape(h, 2)
    else:
        step = jnp.linalg.solve(a, rhs).reshape(h, 2)
    # Newton candidates from the Cauchy point and shorter projected-gradient steps (a safeguard where
    # the model is poor), projected at once; with the current point and the Cauchy point all are
    # evaluated at once and the lowest AL value kept: monotone descent.
    raw = [u_c[None] + ts[:, None, None] * step[None], u[None] - gs[:, None, None] * g2[None] / metric[None]]
    if g_limit is not None:
        # Polish: also the Newton and gradient steps in omega alone (v kept: e.g. turning in place
        # at the pinch, which moves no position) and in v alone.
        for m in (jnp.asarray([0.0, 1.0], dtype), jnp.asarray([1.0, 0.0], dtype)):
            raw += [u[None] + ts[:, None, None] * (m * step)[None], u[None] - gs[:, None, None] * (m * g2 / metric)[None]]
    raw = jnp.concatenate(raw, axis=0)
    cands = jnp.concatenate([u[None], u_c[None], project_fused(raw, lo, hi, kappa, eps, metric[None])], axis=0)
    vals, gvals, jvals, rolls = _al_many(config, k, d, cands, mu, rho)
    if g_limit is not None:
        ok = jnp.all(gvals <= g_limit, axis=1) | (jnp.arange(cands.shape[0]) == 0)
        vals = jnp.where(ok, jvals, jnp.inf)
    vals = jnp.where(jnp.isfinite(vals), vals, jnp.inf)
    best = jnp.arange(cands.shape[0]) == jnp.argmin(vals)
    u_next = jnp.sum(jnp.where(best[:, None, None], cands, 0.0), axis=0)
    g_next = jnp.sum(jnp.where(best[:, None], gvals, 0.0), axis=0)
    j_next = jnp.sum(jnp.where(best, jvals, 0.0))
    roll_next = tuple(jnp.sum(jnp.where(best[:, None], r, 0.0), axis=0) for r in rolls)
    return u_next, g_next, j_next, stat, roll_next


def _schedule(config: NMPCConfig):
    """Per-iteration (eps (T,), round_end (T,) bool) of the flattened AL rounds."""
    n_h = config.homotopy_rounds
    eps, end = [], []
    for r in range(config.outer_iterations):
        n = config.inner_iterations
        if r < n_h and config.homotopy_iterations:
            n = config.homotopy_iterations
        eps += [_homotopy_eps(config, r)] * n
        end += [False] * (n - 1) + [True]
    return np.asarray(eps), np.asarray(end)


def _run_newton(config, k: _Consts, d: _Data, u, mu, lo, hi, phase="all", carry=None):
    """AL rounds of projected Gauss-Newton iterations from one start (flat ``lax.scan`` loops).

    One iteration (:func:`_newton_step`), with the Gauss-Newton model (g, H) of the AL function at u
    (:func:`_gauss_newton`):

    1. Cauchy point ``u_c = P_D(u - g / D)`` with D the absolute row sums of H (Gershgorin: the
       projected gradient step that decreases the Gauss-Newton model), P_D the exact projection in
       the D-norm;
    2. the constraints active at u_c fix a subspace (per step: free, along one edge, or fixed, a
       block-diagonal projector P); the Newton step of the model in that subspace,
       ``(P H P + I - P) s = -P grad m(u_c)`` (one Cholesky solve);
    3. candidates u, u_c, ``P_D(u_c + t s)`` for the ``line_search`` factors t and
       ``P_D(u - t g / D)`` for the ``gradient_steps`` factors are all evaluated at once (no
       sequential backtracking) and the one of lowest AL value is kept: monotone descent.

    The rounds are one scan over all iterations; the last iteration of each round updates the
    multipliers and penalties from the d_C residuals of the kept candidate. The homotopy rounds (whose
    control set shrinks from round to round) are a scan of their own that first projects the current
    point onto the round's set (in the R-norm); the later rounds keep the true set.

    Also kept: the feasible iterate (d_C <= d_max everywhere, true control set) of lowest cost seen,
    the start included, so that a start that was feasible is not lost when the AL later stalls outside
    the tube.

    Returns (u, mu, stat, u_feasible): the controls, the updated multipliers, the stationarity measure
    of the last iteration (see :func:`_newton_step`) and that feasible iterate (the start if none).
    ``phase="open"`` runs the homotopy rounds only and returns the loop state, which
    ``phase="main", carry=...`` continues (for pruning starts in between, see ``keep_starts``).
    """
    dtype = d.x0.dtype
    eps_s, end_s = _schedule(config)
    n_open = sum(config.homotopy_iterations or config.inner_iterations for _ in range(config.homotopy_rounds))
    kappa = config.kappa_max_rad_mm

    g_ok = _G_FEASIBLE(config)

    def keep(u, g, j, u_keep, j_keep, eps):
        # The feasible point of lowest cost seen (d_C <= d_max, and in the true control set).
        ok = (jnp.max(g) <= g_ok) & (eps == config.eps_mm_s) & (j < j_keep)
        return jnp.where(ok, u, u_keep), jnp.where(ok, j, j_keep)

    def rollout_at(u):
        return tuple(a[0] for a in _rollout_many(k, d.x0, u[None, :, 0], u[None, :, 1], d.gain))

    def body(carry, xs, opened):
        # The carry holds u's rollout (the kept candidate's, from the line search): the next model
        # reuses it instead of rolling u out again (about 5% of a fast solve on CPU; same results).
        u, mu, rho, _, u_keep, j_keep, roll = carry
        eps, end = xs
        if opened:
            u = project_fused(u, lo, hi, kappa, eps, d.r)
            roll = None  # u moved: the model rolls it out
        u, g, j, stat, roll = _newton_step(config, k, d, u, mu, rho, eps, lo, hi, rollout=roll)
        u_keep, j_keep = keep(u, g, j, u_keep, j_keep, eps)
        mu_up = jnp.clip(mu + rho * g, 0.0, config.multiplier_max)
        # Stiffen only the constraints still violated (by more than 1e-4 in g units, ~1e-4 d_max).
        rho_up = jnp.where(g > 1e-4, jnp.minimum(rho * config.rho_growth, config.rho_max), rho)
        return (u, jnp.where(end, mu_up, mu), jnp.where(end, rho_up, rho), stat, u_keep, j_keep, roll), None

    # Reverse mode through the scans saves only each iteration's carry and recomputes the iteration
    # (jax.checkpoint): otherwise it stacks hundreds of intermediates per iteration, and the gradient
    # program of even a reduced solve took 48 s instead of 28 s to compile on the 2-core CPU. The
    # forward program is the same.
    xs = (jnp.asarray(eps_s, dtype), jnp.asarray(end_s))
    if phase in ("all", "open"):
        rho = jnp.full(mu.shape, config.rho_init, dtype)
        _, g0, j0, roll0 = _al_many(config, k, d, u[None], mu, rho)
        u_keep, j_keep = keep(u, g0[0], j0[0], u, jnp.asarray(jnp.inf, dtype), jnp.asarray(config.eps_mm_s, dtype))
        carry = (u, mu, rho, jnp.zeros((), dtype), u_keep, j_keep, tuple(a[0] for a in roll0))
        if n_open:
            carry, _ = jax.lax.scan(jax.checkpoint(functools.partial(body, opened=True)), carry,
                                    jax.tree.map(lambda a: a[:n_open], xs), unroll=config.scan_unroll)
            u_p = project_fused(carry[0], lo, hi, kappa, config.eps_mm_s, d.r)
            carry = (u_p,) + carry[1:6] + (rollout_at(u_p),)
        if phase == "open":
            return carry
    carry, _ = jax.lax.scan(jax.checkpoint(functools.partial(body, opened=False)), carry,
                            jax.tree.map(lambda a: a[n_open:], xs), unroll=config.scan_unroll)
    return carry[0], carry[1], carry[3], carry[4]


@kinematic.full_precision
def solve(
    config: NMPCConfig,
    x0: jax.Array,
    u_rl: jax.Array,
    x_ref: jax.Array,
    path_xy: jax.Array,
    warm: WarmStart | None = None,
    weights: CostWeights | None = None,
    heading_gain=1.0,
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
      heading_gain: () the model's heading gain g, rad of projected tip heading per rad of rotation
        (1, the default, is the method's model; see :mod:`~endojax.control.kinematic`).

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
    k = _consts(h, config.dt_s, config.smoothing)
    seg = kinematic.polyline_segments(path_xy)
    # The AL aims inside d_max at every step (braking's tube only enters the selection, see below).
    d = _Data(
        x0=x0,
        u_rl=u_rl,
        x_ref=x_ref,
        seg=seg,
        sw=_state_weights(config, w),
        rw=(1.0 - w.lambda_mpc) * w.r,
        r=w.r,
        dm=jnp.full((h - 1,), (1.0 - config.d_backoff) * config.d_max_mm, dtype),
        gain=jnp.asarray(heading_gain, dtype),
    )
    if d.gain.shape != ():
        raise ValueError(f"solve: heading_gain must be a scalar per instance; got shape {d.gain.shape}")
    r_metric = jnp.broadcast_to(w.r, (h, 2))

    warm = cold_start(config, dtype) if warm is None else warm
    u_first = jnp.where(warm.valid, warm.u, jnp.broadcast_to(u_rl, (h, 2)))
    mu0 = jnp.where(warm.valid, warm.multipliers, jnp.zeros((h - 1,), dtype))
    starts = [u_first]
    for name in config.starts:
        starts.append(_extra_start(config, name, x0, u_rl, x_ref, d.gain))
    u0 = project_fused(jnp.stack(starts), lo, hi, kappa, eps, r_metric)
    mu0 = jnp.broadcast_to(mu0, (len(starts), h - 1))

    if config.method == "fista":
        return _solve_fista(config, mats, d, u0, mu0, lo, hi)
    n_keep = int(config.keep_starts)
    start_ids = jnp.arange(len(starts))
    if len(starts) == 1:  # no vmap over a single start
        out = [a[None] for a in _run_newton(config, k, d, u0[0], mu0[0], lo, hi)]
    elif 0 < n_keep < len(starts) and config.homotopy_rounds > 0:
        # All starts through the homotopy rounds, then only the n_keep best of them (feasible and
        # cheapest first, else least violating) through the remaining rounds.
        opened = jax.vmap(lambda uu, mm: _run_newton(config, k, d, uu, mm, lo, hi, phase="open"))(u0, mu0)
        _, g_o, j_o, _ = jax.vmap(lambda uu, mm, rr: _al_many(config, k, d, uu[None], mm, rr))(opened[0], opened[1],
                                                                                        opened[2])
        viol = jnp.max(g_o[:, 0], axis=-1)
        feas = viol <= _G_FEASIBLE(config)
        key = jnp.where(jnp.any(feas), jnp.where(feas, j_o[:, 0], jnp.inf), viol)
        sel = jnp.argsort(key)[:n_keep]
        kept = jax.tree.map(lambda a: jnp.take(a, sel, axis=0), opened)
        out = jax.vmap(lambda c: _run_newton(config, k, d, None, None, lo, hi, phase="main", carry=c))(kept)
        start_ids = sel
        starts = [None] * n_keep
    else:
        out = jax.vmap(lambda uu, mm: _run_newton(config, k, d, uu, mm, lo, hi))(u0, mu0)
    # Each start's final point and the feasible iterate it kept, braking (u = 0: admissible, and
    # inside the tube by its construction) and each final point scaled back towards braking,
    # t u for the fallback_scales t (admissible: the control set is star-shaped about u = 0). The
    # scaled points matter where the AL ends outside the tube (few rounds, a tip near the wall):
    # braking alone would then win for every lambda and intent, the scaled points still depend on
    # them. The selection below checks them all.
    n_s = len(starts)
    scales = jnp.asarray(config.fallback_scales, dtype)
    n_t = len(config.fallback_scales)
    scaled = (scales[:, None, None, None] * out[0][None]).reshape(n_t * n_s, h, 2)
    u_all = jnp.concatenate([out[0], out[3], jnp.zeros((1, h, 2), dtype), scaled], axis=0)
    mu_all = jnp.concatenate([out[1], out[1], out[1][:1]] + [out[1]] * n_t, axis=0)
    stat_all = jnp.concatenate([out[2], out[2], out[2][:1]] + [out[2]] * n_t, axis=0)

    # Cost and d_C violation (all segments) of every start's result: one batched rollout.
    comps = _rollout_many(k, x0, u_all[..., 0], u_all[..., 1], d.gain)
    j_all = jnp.sum(d.rw * (u_all - u_rl) ** 2, axis=(1, 2))
    for i in range(5):
        j_all = j_all + jnp.sum(d.sw[:, i] * (comps[i][:, 1:] - x_ref[1:, i]) ** 2, axis=1)
    d2 = _min_sq_distance(comps[0][:, 2:], comps[1][:, 2:], d.seg)
    dist = jnp.sqrt(d2)
    # The fallback bound when no candidate meets d_max (an infeasible start: the tip already outside,
    # or its velocity carrying it out): b_k = max(d_max, d_C of braking at x_k), k = 2..H. No plan may
    # be farther out than stopping would leave it at any step; braking (row 2 n_s) meets it, so a
    # choice always exists, and the cost (hence lambda and the intent) still chooses among the plans
    # that do no worse than stopping, rather than the one least violating plan, the same for every
    # lambda. Where braking stays inside the tube this is d_max.
    bound = jnp.maximum(jnp.asarray(config.d_max_mm, dtype), dist[2 * n_s])  # (H - 1,)
    viol_all = jnp.max(jnp.maximum(dist - config.d_max_mm, 0.0), axis=1)  # reported: against d_max
    viol_tube = jnp.max(jnp.maximum(dist - bound, 0.0), axis=1)  # = viol_all wherever braking is inside
    # Keep the feasible candidate (d_C <= d_max, to 1e-3 d_max) of lowest cost; if there is none
    # (an infeasible start: braking leaves the tube and no candidate stays in it), the candidate of
    # lowest cost among those no farther out than braking at any step (braking is one of them).
    feasible_d = viol_all <= 1e-3 * config.d_max_mm
    in_d = jnp.any(feasible_d)
    feasible = jnp.where(in_d, feasible_d, viol_tube <= 1e-3 * config.d_max_mm)
    key = jnp.where(jnp.any(feasible), jnp.where(feasible, j_all, jnp.inf), viol_tube)
    best = jnp.argmin(key)
    onehot = jnp.arange(u_all.shape[0]) == best
    pick = lambda a: jnp.sum(jnp.where(onehot.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0), axis=0)  # noqa: E731
    u = pick(u_all)
    x = jnp.stack([pick(c) for c in comps], axis=-1)
    cost, viol = pick(j_all), pick(viol_all)
    if config.polish_iterations:
        # Feasible polish, only where no start's final point was kept (the AL ended outside the tube
        # or above a feasible iterate, and a kept iterate, braking or a scaled-back point won): from
        # that point, projected Gauss-Newton steps of the AL model that keep only candidates inside
        # the bound the selection used (d_max, else braking's tube), by cost J: monotone feasible
        # descent towards this lambda's feasible optimum. Without it braking, where it wins, is the
        # same for every lambda and intent.
        mu_p = pick(mu_all)
        rho_p = jnp.full((h - 1,), config.rho_init, dtype)
        limit = jnp.where(in_d, jnp.asarray(config.d_max_mm, dtype), bound)
        g_lim = _g_of_d2(limit * limit, d.dm)

        def polish(uu, _):
            return _newton_step(config, k, d, uu, mu_p, rho_p, eps, lo, hi, g_limit=g_lim)[0], None

        def polished(uu):
            uu, _ = jax.lax.scan(jax.checkpoint(polish), uu, None, length=int(config.polish_iterations))
            comps_p = _rollout_many(k, x0, uu[None, :, 0], uu[None, :, 1], d.gain)
            xx = jnp.stack([c[0] for c in comps_p], axis=-1)
            jj = jnp.sum(d.rw * (uu - u_rl) ** 2) + jnp.sum(d.sw * (xx[1:] - x_ref[1:]) ** 2)
            dist_p = jnp.sqrt(_min_sq_distance(xx[2:, 0], xx[2:, 1], d.seg))
            return uu, xx, jj, jnp.max(jnp.maximum(dist_p - config.d_max_mm, 0.0))

        u, x, cost, viol = jax.lax.cond(best >= n_s, polished, lambda uu: (uu, x, cost, viol), u)
    return Solution(
        u=u,
        x=x,
        cost=cost,
        multipliers=pick(mu_all),
        grad_norm=pick(stat_all),
        d_violation_mm=viol,
        box_violation=jnp.max(box_violation(u, lo, hi)),
        curvature_violation_rad_s=jnp.max(curvature_violation(u, kappa, eps)),
        start=jnp.where(best == 2 * n_s, 1 + len(config.starts),
                        jnp.where(best > 2 * n_s, 2 + len(config.starts), jnp.take(start_ids, best % n_s))),
    )


def _solve_fista(config, mats, d: _Data, u0, mu0, lo, hi) -> Solution:
    """The ``method="fista"`` path of :func:`solve` (the earlier first-order solver)."""
    kappa, eps = config.kappa_max_rad_mm, config.eps_mm_s
    x0 = d.x0
    run = jax.vmap(lambda uu, mm: _run(config, mats, d, uu, mm, lo, hi))
    u_all, mu_all, last_mu, last_rho, metric = run(u0, mu0)

    def evaluate(uu):
        comps = _predict(mats, d, uu)
        dist = jnp.sqrt(kinematic.sq_distance_to_segments(comps[0][2:], comps[1][2:], d.seg))
        return _cost(d, comps, uu), jnp.max(jnp.maximum(dist - config.d_max_mm, 0.0))

    j_all, viol_all = jax.vmap(evaluate)(u_all)
    feasible = viol_all <= 1e-3 * config.d_max_mm
    key = jnp.where(jnp.any(feasible), jnp.where(feasible, j_all, jnp.inf), viol_all)
    best = jnp.argmin(key)
    pick = lambda a: a[best]  # noqa: E731
    u, mu = pick(u_all), pick(mu_all)
    last_mu, last_rho, metric = pick(last_mu), pick(last_rho), pick(metric)
    x = kinematic.rollout_closed_form(x0, u, mats, d.gain)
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


def solve_batch(config, x0, u_rl, x_ref, path_xy, warm=None, weights=None, heading_gain=1.0) -> Solution:
    """:func:`solve` vmapped over a leading batch axis (B, ...) of the arrays; weights are shared;
    heading_gain () shared or (B,) per instance."""
    if warm is None:
        warm = jax.vmap(lambda _: cold_start(config, x0.dtype))(jnp.arange(x0.shape[0]))
    gain = jnp.broadcast_to(jnp.asarray(heading_gain, x0.dtype), x0.shape[:1])
    return jax.vmap(lambda a, b, c, e, f, g: solve(config, a, b, c, e, f, weights, g))(
        x0, u_rl, x_ref, path_xy, warm, gain)


__all__ = [
    "NMPCConfig",
    "default_config",
    "named_config",
    "compiler_options",
    "CONFIG_NAMES",
    "FAST_SETTINGS",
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
