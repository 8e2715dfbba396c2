"""The decoupled policy: a learned intent refined by the NMPC before it is executed.

``refine(act, config)`` wraps any policy ``act(obs, carry) -> (u_RL, carry)`` (batched or not)
into ``act_refined(obs, carry, tip_state, path_xy) -> (u_exec, carry, info)``:

1. ``u_RL`` from the policy (physical units: [v_insert mm/s, omega rad/s]; wrap a policy that
   outputs normalised actions with its scaling first);
2. the reference trajectory along ``path_xy`` from the tip state
   (:func:`~endojax.control.kinematic.reference_trajectory`);
3. one NMPC solve per environment (:func:`~endojax.control.nmpc.solve`), warm-started from the
   previous step's shifted solution held in the carry;
4. ``u_exec = u_0*`` plus diagnostics (:class:`RefineInfo`).

It is pure and jit / vmap friendly: call it inside the batched rollout, or on the output of
``load_policy``. On an episode reset, clear the warm start with :func:`reset_warm_start`.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from endojax.control import kinematic, nmpc


class RefineCarry(NamedTuple):
    """Carry of the refined policy: the wrapped policy's carry and the NMPC warm start
    (``warm`` fields have the batch shape of the tip state in front)."""

    policy: Any
    warm: nmpc.WarmStart


class RefineInfo(NamedTuple):
    """Diagnostics of one refined step; leading axes = batch shape of the tip state.

    u_rl, u_exec: (..., 2) intent and executed action [mm/s, rad/s];
    intervention: (..., 2) |u_exec - u_RL| per component [mm/s, rad/s];
    intervention_norm: (...) sqrt(sum_i r_i (u_exec - u_RL)_i^2), the R-norm (dimensionless,
    1 = a full-range change); d_violation_mm, box_violation, curvature_violation_rad_s: (...)
    constraint residuals of the plan (see :class:`~endojax.control.nmpc.Solution`);
    grad_norm: (...) final projected-gradient norm; cost: (...) NMPC objective;
    start: (...) start kept by the multi-start; plan_xy: (..., H + 1, 2) predicted tip path in mm.
    """

    u_rl: jax.Array
    u_exec: jax.Array
    intervention: jax.Array
    intervention_norm: jax.Array
    d_violation_mm: jax.Array
    box_violation: jax.Array
    curvature_violation_rad_s: jax.Array
    grad_norm: jax.Array
    cost: jax.Array
    start: jax.Array
    plan_xy: jax.Array


def init_carry(policy_carry: Any, config: nmpc.NMPCConfig, batch_shape: tuple = (), dtype=None) -> RefineCarry:
    """The first carry: the policy's own carry plus cold NMPC warm starts of ``batch_shape``."""
    warm = nmpc.cold_start(config, dtype)
    warm = jax.tree.map(lambda a: jnp.broadcast_to(a, tuple(batch_shape) + a.shape), warm)
    return RefineCarry(policy_carry, warm)


def reset_warm_start(carry: RefineCarry, done: jax.Array) -> RefineCarry:
    """Invalidate the warm start where ``done`` (batch shape) is True (new episode there)."""
    valid = carry.warm.valid & ~jnp.asarray(done, bool)
    return carry._replace(warm=carry.warm._replace(valid=valid))


def refine(
    act: Callable[[Any, Any], tuple[jax.Array, Any]],
    config: nmpc.NMPCConfig | None = None,
    weights: nmpc.CostWeights | None = None,
) -> Callable:
    """Wrap a policy into the decoupled (intent -> NMPC -> action) policy.

    Args:
      act: ``act(obs, carry) -> (u_RL, carry)`` with ``u_RL`` of shape (..., 2) in mm/s, rad/s.
      config: NMPC settings (lambda_mpc, horizon, limits, iterations, and ``tip_heading``: "lumen"
        gives the model the centreline's heading at the tip instead of the tip's own); default
        :func:`~endojax.control.nmpc.default_config` (the accurate settings). Along a rollout, where
        every solve after the first is warm-started, ``NMPCConfig.fast()`` is about 14x cheaper
        (docs/nmpc.md has both measured against IPOPT).
      weights: optional :class:`~endojax.control.nmpc.CostWeights` overriding the config's.

    Returns:
      ``act_refined(obs, carry, tip_state, path_xy) -> (u_exec, carry, info)`` where carry is a
      :class:`RefineCarry` (start from :func:`init_carry`), ``tip_state`` is (..., 5)
      [x, y, vx, vy, theta] in mm, mm/s, rad with the same batch shape as ``u_RL``, and
      ``path_xy`` is (..., M, 2) (or (M, 2), shared) the projected centreline to the target in mm;
      ``heading_gain`` () or (...) is the model's g (1: the method's model; the env's
      ``state.info["heading_gain"]`` is the J-tip's, see :mod:`~endojax.control.kinematic`).
    """
    config = nmpc.default_config() if config is None else config
    h = config.horizon

    def solve_one(x0, u_rl, path, warm, gain):
        if config.tip_heading == "lumen":
            x0 = kinematic.lumen_aligned_state(x0, path)
        v_ref = config.v_ref_mm_s
        if config.v_ref_mode == "intent":
            v_ref = jnp.clip(u_rl[0], 0.0, config.v_ref_mm_s)
        x_ref = kinematic.reference_trajectory(x0, path, h, config.dt_s, v_ref)
        if config.heading_ref_mode == "intent":
            k = jnp.arange(h + 1, dtype=x0.dtype)
            x_ref = x_ref.at[:, 4].set(x0[4] + gain * u_rl[1] * config.dt_s * k)
        return nmpc.solve(config, x0, u_rl, x_ref, path, warm, weights, gain)

    def act_refined(obs, carry: RefineCarry, tip_state: jax.Array, path_xy: jax.Array, heading_gain=1.0):
        u_rl, policy_carry = act(obs, carry.policy)
        batch = tip_state.shape[:-1]
        if tip_state.shape[-1] != 5 or u_rl.shape != batch + (2,):
            raise ValueError(
                f"refine: tip_state must be (..., 5) and the policy's u_RL (..., 2) with the same batch "
                f"shape; got tip_state {tip_state.shape}, u_RL {u_rl.shape}."
            )
        if path_xy.ndim == 2:
            path_xy = jnp.broadcast_to(path_xy, batch + path_xy.shape)
        if path_xy.shape[:-2] != batch or path_xy.shape[-1] != 2:
            raise ValueError(
                f"refine: path_xy must be (M, 2) or (..., M, 2) with the tip state's batch shape {batch}; "
                f"got {path_xy.shape}."
            )
        dtype = jnp.result_type(tip_state, u_rl, path_xy)
        n = math.prod(batch)
        flat = lambda a, tail: jnp.reshape(a, (n,) + tail)  # noqa: E731
        warm = jax.tree.map(lambda a: flat(a, a.shape[len(batch) :]), carry.warm)
        warm = warm._replace(u=warm.u.astype(dtype), multipliers=warm.multipliers.astype(dtype))
        sol = jax.vmap(solve_one)(
            flat(tip_state.astype(dtype), (5,)),
            flat(u_rl.astype(dtype), (2,)),
            flat(path_xy.astype(dtype), path_xy.shape[-2:]),
            warm,
            flat(jnp.broadcast_to(jnp.asarray(heading_gain, dtype), batch), ()),
        )
        new_warm = jax.vmap(nmpc.shift)(sol)
        unflat = lambda a: jnp.reshape(a, batch + a.shape[1:])  # noqa: E731
        sol = jax.tree.map(unflat, sol)
        new_warm = jax.tree.map(unflat, new_warm)
        u_exec = sol.u[..., 0, :]
        r = nmpc.cost_weights(config, dtype).r if weights is None else weights.r
        diff = u_exec - u_rl.astype(dtype)
        info = RefineInfo(
            u_rl=u_rl,
            u_exec=u_exec,
            intervention=jnp.abs(diff),
            intervention_norm=jnp.sqrt(jnp.sum(r * diff * diff, axis=-1)),
            d_violation_mm=sol.d_violation_mm,
            box_violation=sol.box_violation,
            curvature_violation_rad_s=sol.curvature_violation_rad_s,
            grad_norm=sol.grad_norm,
            cost=sol.cost,
            start=sol.start,
            plan_xy=sol.x[..., :2],
        )
        return u_exec, RefineCarry(policy_carry, new_warm), info

    return act_refined


__all__ = ["RefineCarry", "RefineInfo", "init_carry", "reset_warm_start", "refine"]
