"""A fixed-work Newton solver for MuJoCo's constraint problem, with an exact line search.

``mjx.solve`` minimises MuJoCo's primal cost over the accelerations ``a`` (nv,),

    f(a) = 1/2 (a - a_s)^T M (a - a_s) + sum_i act_i(a) 1/2 D_i (J_i a - aref_i)^2,

(``a_s`` the unconstrained acceleration, ``M a_s = qfrc_smooth``; a row is active where it pushes, ``J_i a < aref_i``,
equality rows always), by Newton steps with an iterative line search, both ``while`` loops that stop on a tolerance.
Under ``vmap`` on a GPU those loops run until the slowest environment of the batch has converged, each trip a chain
of small kernels (session 31's trace: the line search's fused body was the solve's largest kernel, 17% of it).

Here both loops are fixed work, which is what a batch wants:

* ``iterations`` Newton steps ``s = -H^-1 grad``, ``H = M + J^T diag(D act) J`` (one Cholesky each, as MuJoCo's);
* along ``s`` the cost is a convex piecewise quadratic in the step length, with a break where a row switches
  (``alpha_i = -(J_i a - aref_i) / (J_i s)``). Its derivative is evaluated at every break at once (an
  (nefc + 1, nefc) table, no sort), the last break where it is still <= 0 found, and the quadratic there
  minimised exactly. No tolerance, no loop.

Pyramidal cones only (every contact row is its own unilateral row, as the guidewire's MJCF has it) and no friction
loss rows (``nf == 0``); other models are refused (``ValueError``) when the solve is traced. The outputs are those
of ``mjx.solve`` (``qacc``, ``qfrc_constraint``, ``efc_force``) and ``qacc_smooth`` (the solve factorises ``M``
itself); the warm start is chosen as MuJoCo does (the lower cost of ``qacc_warmstart`` and ``qacc_smooth``).
``solve(..., kernel="pallas")`` runs the same arithmetic as one GPU kernel per environment (``newton_pallas``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from endojax.sim import newton_pallas


def exact_step(jar, jv, d_efc, eq, g0, c0):
    """The step length alpha >= 0 minimising the cost along a search direction.

    Along ``a + alpha s`` the cost is ``gauss(alpha) + sum_i act_i(alpha) 1/2 D_i (jar_i + alpha jv_i)^2`` with
    ``gauss' = g0 + alpha c0`` (``g0 = s . (M a - qfrc_smooth)``, ``c0 = s . M s > 0``) and ``act_i(alpha) =
    eq_i | (jar_i + alpha jv_i < 0)``: convex, continuously differentiable, quadratic between the rows' breaks.

    Args:
      jar: (nefc,) ``J a - aref`` at the current point; jv: (nefc,) ``J s``; d_efc: (nefc,) the rows' D;
      eq: (nefc,) bool, rows always active; g0, c0: () the Gauss term's slope and curvature along s.

    Returns:
      () alpha.
    """
    dtype = jar.dtype
    brk = jnp.where(eq | (jv == 0.0), 0.0, -jar / jnp.where(jv == 0.0, 1.0, jv))
    brk = jnp.where(brk > 0.0, brk, 0.0)  # breaks at or behind the start are the start
    alphas = jnp.concatenate([jnp.zeros((1,), dtype), brk])  # (nefc + 1,) candidate left ends
    r = jar[None, :] + alphas[:, None] * jv[None, :]  # (nefc + 1, nefc) residuals at each candidate
    # Right of a candidate the row is active if it is negative there, or zero and decreasing.
    act = eq[None, :] | (r < 0.0) | ((r == 0.0) & (jv[None, :] < 0.0))
    # Row k's own break: it switches exactly there (rounding must not decide its side).
    own = jnp.concatenate([jnp.zeros((1, jar.shape[0]), bool), jnp.eye(jar.shape[0], dtype=bool)], axis=0)
    act = jnp.where(own & ~eq[None, :], jv[None, :] < 0.0, act)
    slope = g0 + alphas * c0 + jnp.sum(jnp.where(act, d_efc * jv * r, 0.0), axis=1)  # f'(alpha_k) (nefc + 1,)
    curv = c0 + jnp.sum(jnp.where(act, d_efc * jv * jv, 0.0), axis=1)  # f'' right of alpha_k
    # The minimiser lies right of the largest candidate whose slope is still <= 0 (the slope is non-decreasing).
    left = jnp.where(slope <= 0.0, alphas, -1.0)
    k = jnp.argmax(left)
    pick = jnp.arange(alphas.shape[0]) == k  # one-hot, not a gather
    a_k = jnp.sum(jnp.where(pick, alphas, 0.0))
    s_k = jnp.sum(jnp.where(pick, slope, 0.0))
    h_k = jnp.sum(jnp.where(pick, curv, 0.0))
    alpha = a_k - s_k / jnp.maximum(h_k, jnp.finfo(dtype).tiny)
    # Where even the start's slope is positive (s is not a descent direction: rounding at convergence), stay.
    return jnp.where(jnp.max(left) >= 0.0, jnp.maximum(alpha, 0.0), 0.0)


KERNELS = ("xla", "pallas")


def solve(m: mjx.Model, d: mjx.Data, iterations: int, kernel: str = "xla") -> mjx.Data:
    """``mjx.solve`` with ``iterations`` Newton steps and exact line searches (module docstring).

    Uses ``d._impl.M`` (dense; for the guidewire the implicit update's matrix, see ``physics._implicit_solve``),
    ``d.qfrc_smooth``, ``d.qacc_warmstart`` and the ``efc_`` rows, and sets ``qacc_smooth = M^-1 qfrc_smooth``
    itself (``d._impl.qLD`` is left as it is), ``qacc``, ``qfrc_constraint`` and ``efc_force``. One environment;
    ``vmap`` it. Every product is traced at full float32 precision. ``kernel``: "xla" (jax.numpy) or "pallas" (the
    whole solve as one kernel per environment, ``endojax.sim.newton_pallas``; interpreted, hence slow, off a GPU).
    """
    if kernel not in KERNELS:
        raise ValueError(f"newton.solve: kernel={kernel!r}, choose from {KERNELS}")
    # In TF32 (JAX's GPU default) the residuals J a - aref misplace the rows' switches and the Hessian loses
    # definiteness: on an H200 a fifth of the env steps went non-finite (session 34).
    with jax.default_matmul_precision("highest"):
        return _solve(m, d, iterations, kernel)


def _solve(m: mjx.Model, d: mjx.Data, iterations: int, kernel: str) -> mjx.Data:
    if m.opt.cone != mjx.ConeType.PYRAMIDAL or int(d._impl.nf) != 0:
        raise ValueError(f"endojax.sim.newton solves pyramidal cones without friction-loss rows; this model has "
                         f"cone {m.opt.cone} and {int(d._impl.nf)} friction-loss rows")
    impl = d._impl
    jac, d_efc, aref, ne = impl.efc_J, impl.efc_D, impl.efc_aref, int(impl.ne)
    mass, fs = impl.M, d.qfrc_smooth
    warmstart = not int(m.opt.disableflags) & int(mjx.DisableBit.WARMSTART)
    impl_solve = newton_pallas.solve if kernel == "pallas" else solve_arrays
    qs, a, force, qfrc = impl_solve(mass, jac, d_efc, aref, ne, fs, d.qacc_warmstart, iterations, warmstart)
    return d.tree_replace({"qacc_smooth": qs, "qacc": a, "qfrc_constraint": qfrc, "_impl.efc_force": force})


def solve_arrays(mass, jac, d_efc, aref, ne: int, fs, warm, iterations: int, warmstart: bool = True):
    """The solve on plain arrays, one environment; ``newton_pallas.solve`` is the same as one kernel.

    Args:
      mass: (nv, nv); jac: (nefc, nv); d_efc, aref: (nefc,); ne: the leading equality rows; fs: (nv,)
        ``qfrc_smooth``; warm: (nv,) ``qacc_warmstart``; iterations: Newton steps; warmstart: start from the
        lower-cost of ``warm`` and ``qacc_smooth`` (MuJoCo's choice), else from ``qacc_smooth``.

    Returns:
      qacc_smooth (nv,), qacc (nv,), efc_force (nefc,), qfrc_constraint (nv,).
    """
    qs = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(mass), fs)  # as mjx.factor_m + cho_solve
    eq = jnp.arange(jac.shape[0]) < int(ne)

    def rows(a):  # (nefc,) residuals J a - aref and the rows that push there
        jar = jac @ a - aref
        return jar, eq | (jar < 0.0)

    def cost(a):  # f(a), the module docstring's
        jar, act = rows(a)
        da = a - qs
        return 0.5 * da @ (mass @ da) + 0.5 * jnp.sum(jnp.where(act, d_efc * jar * jar, 0.0))

    a = jnp.where(cost(warm) < cost(qs), warm, qs) if warmstart else qs
    a = iterate(mass, jac, d_efc, aref, ne, fs, a, iterations)
    jar, act = rows(a)
    force = jnp.where(act, -d_efc * jar, 0.0)
    return qs, a, force, jac.T @ force


def iterate(mass, jac, d_efc, aref, ne: int, fs, a0, iterations: int):
    """``iterations`` Newton steps with exact line searches from ``a0``; one environment.

    Args: mass (nv, nv); jac (nefc, nv); d_efc, aref (nefc,); ne: leading equality rows; fs (nv,)
    ``qfrc_smooth``; a0 (nv,). Returns (nv,) accelerations.
    """
    eq = jnp.arange(jac.shape[0]) < int(ne)

    def body(a, _):
        jar = jac @ a - aref
        w = jnp.where(eq | (jar < 0.0), d_efc, 0.0)
        gauss = mass @ a - fs  # the Gauss term's gradient
        grad = gauss + jac.T @ (w * jar)
        # (H is symmetric up to rounding and the factorisation reads one triangle: no symmetrising pass)
        chol = jax.lax.linalg.cholesky(mass + (jac.T * w) @ jac, symmetrize_input=False)
        s = -jax.scipy.linalg.cho_solve((chol, True), grad)
        alpha = exact_step(jar, jac @ s, d_efc, eq, s @ gauss, s @ (mass @ s))
        return a + alpha * s, None

    a, _ = jax.lax.scan(body, a0, None, length=int(iterations))
    return a
