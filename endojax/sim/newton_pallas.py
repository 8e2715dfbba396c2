"""The fixed-work Newton solve of ``endojax.sim.newton`` as one Pallas kernel per environment.

XLA runs the batched solve as a chain of kernels per Newton step (the Hessian's product, cuSOLVER's batched
Cholesky, two triangular solves, the line-search table, ...), each reading the environments' ``(nefc, nv)``
Jacobians and ``(nv, nv)`` matrices from memory again: on an H100 the solve was 61% of the physics step and its
Cholesky and triangular solves alone 29% (session 31's kernel trace). Here one program per environment keeps its
matrices on chip for the whole solve: ``M``'s factorisation for ``qacc_smooth``, MuJoCo's warm-start choice, the
iterations (the Hessian as one ``(nv, nefc) @ (nefc, nv)`` product at IEEE float32, never TF32; each linear solve as
``nv`` Gauss-Jordan elimination steps, or a Cholesky factorisation and two substitutions; the exact line search's
``(nefc, nefc)`` table of ``newton.exact_step`` in blocks of candidates), and the forces.

The arithmetic is ``newton.solve_arrays``'s (the same Newton steps and the same candidate picked by the line
search), so the two agree up to float rounding (``tests/test_newton.py``). Triton needs power-of-two blocks: the
wrapper pads ``nv`` with identity rows of ``M`` and ``nefc`` with empty rows (``D = 0``), at least one, which then
stands for the line search's start (its break is at 0). Off a GPU the kernel runs in Pallas's interpreter (slow;
for tests).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl


LINEAR = ("gauss_jordan", "cholesky")


def _pow2(n: int) -> int:
    return max(16, 1 << (int(n) - 1).bit_length())


def solve(mass, jac, d_efc, aref, ne: int, fs, warm, iterations: int, warmstart: bool = True, *,
          num_warps: int = 1, linear: str = "gauss_jordan", line_chunk: int = 16, reload: bool = False,
          interpret: bool | None = None):
    """The whole fixed-work solve of one environment (``vmap`` it): ``newton.solve_arrays``'s arithmetic in one kernel.

    Args:
      mass: (nv, nv) the solve's mass matrix; jac: (nefc, nv) ``efc_J``; d_efc, aref: (nefc,) ``efc_D``,
        ``efc_aref``; ne: the number of leading equality rows (always active); fs: (nv,) ``qfrc_smooth``;
        warm: (nv,) ``qacc_warmstart``; iterations: Newton steps; warmstart: start from the lower-cost of
        ``warm`` and ``qacc_smooth`` (MuJoCo's choice) instead of ``qacc_smooth``; num_warps: Triton warps per program.
      linear: the linear solves, "gauss_jordan" (``nv`` elimination steps, each clearing a column above and below
        the pivot: half the sequential steps of "cholesky", a factorisation then two substitutions); line_chunk: the
        line search's candidates per block of its table (0: all ``nefc`` at once, an ``(nefc, nefc)`` table).
      reload: read ``M`` and ``J`` from memory at each use instead of holding them in registers for the whole solve
        (fewer registers, more programs per SM; the same values).
      interpret: run Pallas's interpreter instead of the Triton kernel (None: off a GPU only).

    Returns:
      qacc_smooth (nv,) ``M^-1 qfrc_smooth``, qacc (nv,), efc_force (nefc,), qfrc_constraint (nv,).
    """
    if linear not in LINEAR:
        raise ValueError(f"newton_pallas.solve: linear={linear!r}, choose from {LINEAR}")
    nv, nefc = mass.shape[0], jac.shape[0]
    n, r = _pow2(nv), _pow2(nefc + 1)  # at least one empty row: the line search's start candidate
    dtype = mass.dtype
    pm = jnp.eye(n, dtype=dtype).at[:nv, :nv].set(mass)
    pj = jnp.zeros((r, n), dtype).at[:nefc, :nv].set(jac)
    pad_r = lambda v: jnp.zeros((r,), dtype).at[:nefc].set(v)  # noqa: E731
    pad_n = lambda v: jnp.zeros((n,), dtype).at[:nv].set(v)  # noqa: E731
    chunk = r if int(line_chunk) <= 0 else min(r, _pow2(line_chunk))
    kernel = functools.partial(_kernel, ne=int(ne), iterations=int(iterations), warmstart=bool(warmstart),
                               linear=linear, chunk=chunk, reload=bool(reload))
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    call = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((n,), dtype), jax.ShapeDtypeStruct((n,), dtype),
                   jax.ShapeDtypeStruct((r,), dtype), jax.ShapeDtypeStruct((n,), dtype)),
        interpret=bool(interpret),
        **({} if interpret else {"compiler_params": _triton_params(num_warps)}),
    )
    qs, qacc, force, qfrc = call(pm, pj, pad_r(d_efc), pad_r(aref), pad_n(fs), pad_n(warm))
    return qs[:nv], qacc[:nv], force[:nefc], qfrc[:nv]


def _triton_params(num_warps: int):
    from jax.experimental.pallas import triton as plgpu

    return plgpu.CompilerParams(num_warps=int(num_warps), num_stages=1)


def _kernel(m_ref, j_ref, d_ref, aref_ref, fs_ref, warm_ref, qs_ref, qacc_ref, force_ref, qfrc_ref, *, ne: int,
            iterations: int, warmstart: bool, linear: str, chunk: int, reload: bool):
    d_efc, aref, fs = d_ref[...], aref_ref[...], fs_ref[...]
    n, r = m_ref.shape[0], j_ref.shape[0]
    dtype = m_ref.dtype
    m_held, j_held = (None, None) if reload else (m_ref[...], j_ref[...])

    def mass():  # M: held for the whole solve, or read where it is used
        return m_ref[...] if reload else m_held

    def jac():  # J, likewise
        return j_ref[...] if reload else j_held

    zero = jnp.zeros((), dtype)
    lane_n = jax.lax.broadcasted_iota(jnp.int32, (n,), 0)
    lane_r = jax.lax.broadcasted_iota(jnp.int32, (r,), 0)
    row_nn = jax.lax.broadcasted_iota(jnp.int32, (n, n), 0)
    col_nn = jax.lax.broadcasted_iota(jnp.int32, (n, n), 1)
    lane_c = jax.lax.broadcasted_iota(jnp.int32, (chunk,), 0)
    eq = lane_r < ne

    def matvec(a, x):  # a @ x by a lane reduction: exact float32 (a Triton dot would need 16 columns)
        return jnp.sum(a * x[None, :], axis=1)

    def pick(v, onehot):  # v[k] for a one-hot mask
        return jnp.sum(jnp.where(onehot, v, zero))

    def chol_step(k, carry):  # column k of the Cholesky factor, and forward substitution's step k
        h, low, b, y = carry
        col = jnp.sum(jnp.where(col_nn == k, h, zero), axis=1)
        at_k = lane_n == k
        root = jnp.sqrt(pick(col, at_k))
        lk = jnp.where(lane_n >= k, col / root, zero)
        h = h - lk[:, None] * lk[None, :]
        low = low + jnp.where(col_nn == k, lk[:, None], zero)
        yk = pick(b, at_k) / root
        return h, low, b - lk * yk, y + jnp.where(at_k, yk, zero)

    def back_step(t, carry):  # L^T x = y, from the last row up
        low, y, x = carry
        k = n - 1 - t
        row = jnp.sum(jnp.where(row_nn == k, low, zero), axis=0)
        at_k = lane_n == k
        xk = pick(y, at_k) / pick(row, at_k)
        return low, y - row * xk, x + jnp.where(at_k, xk, zero)

    def jordan_step(k, carry):  # eliminate column k from every other row (no pivoting: h is SPD)
        h, b = carry
        col = jnp.sum(jnp.where(col_nn == k, h, zero), axis=1)
        row = jnp.sum(jnp.where(row_nn == k, h, zero), axis=0)
        at_k = lane_n == k
        f = jnp.where(at_k, zero, col / pick(col, at_k))  # the multipliers of the other rows
        return h - f[:, None] * row[None, :], b - f * pick(b, at_k)

    def spd_solve(h, b):  # h^-1 b (h symmetric positive definite)
        zn = jnp.zeros((n,), dtype)
        if linear == "gauss_jordan":
            h, b = jax.lax.fori_loop(0, n, jordan_step, (h, b))
            return b / jnp.sum(jnp.where(row_nn == col_nn, h, zero), axis=1)
        _, low, _, y = jax.lax.fori_loop(0, n, chol_step, (h, jnp.zeros_like(h), b, zn))
        return jax.lax.fori_loop(0, n, back_step, (low, y, zn))[2]

    def rows(a):  # (r,) residuals J a - aref and the rows that push there
        jar = matvec(jac(), a) - aref
        return jar, eq | (jar < 0.0)

    qs = spd_solve(mass(), fs)
    a = qs
    if warmstart:
        def cost(a):
            jar, act = rows(a)
            da = a - qs
            return 0.5 * jnp.sum(da * matvec(mass(), da)) + 0.5 * jnp.sum(jnp.where(act, d_efc * jar * jar, zero))

        warm = warm_ref[...]
        a = jnp.where(cost(warm) < cost(qs), warm, qs)

    def newton_step(_, a):
        jar, act = rows(a)
        w = jnp.where(act, d_efc, zero)
        gauss = matvec(mass(), a) - fs
        j = jac()
        grad = gauss + jnp.sum(j * (w * jar)[:, None], axis=0)
        hess = mass() + jax.lax.dot_general(j * w[:, None], j, (((0,), (0,)), ((), ())),
                                          precision=jax.lax.Precision.HIGHEST, preferred_element_type=dtype)
        s = spd_solve(hess, -grad)
        # the exact line search (newton.exact_step), with the empty rows' zero breaks as the start
        jv = matvec(jac(), s)
        g0, c0 = jnp.sum(s * gauss), jnp.sum(s * matvec(mass(), s))
        still = eq | (jv == 0.0)
        brk = jnp.where(still, zero, -jar / jnp.where(jv == 0.0, 1.0, jv))
        brk = jnp.where(brk > 0.0, brk, zero)
        # The candidates in blocks of `chunk` rows of the (candidates, rows) table; across blocks the later one
        # wins only with a strictly larger step (argmax's first-of-equals, as within a block).
        best, a_k, s_k, h_k = -2.0 * jnp.ones((), dtype), zero, zero, zero
        for base in range(0, r, chunk):
            sel = lane_c[:, None] + base == lane_r[None, :]  # (chunk, r): candidate i is row base + i's break
            alphas = jnp.sum(jnp.where(sel, brk[None, :], zero), axis=1)
            res = jar[None, :] + alphas[:, None] * jv[None, :]
            on = eq[None, :] | (res < 0.0) | ((res == 0.0) & (jv[None, :] < 0.0))
            on = jnp.where(sel & ~eq[None, :], (jv < 0.0)[None, :], on)  # a row's own break decides its side
            slope = g0 + alphas * c0 + jnp.sum(jnp.where(on, (d_efc * jv)[None, :] * res, zero), axis=1)
            curv = c0 + jnp.sum(jnp.where(on, (d_efc * jv * jv)[None, :], zero), axis=1)
            left = jnp.where(slope <= 0.0, alphas, -1.0)
            top = jnp.max(left)
            at = lane_c == jnp.min(jnp.where(left == top, lane_c, chunk))
            wins = top > best
            best = jnp.where(wins, top, best)
            a_k = jnp.where(wins, pick(alphas, at), a_k)
            s_k = jnp.where(wins, pick(slope, at), s_k)
            h_k = jnp.where(wins, pick(curv, at), h_k)
        alpha = a_k - s_k / jnp.maximum(h_k, jnp.finfo(dtype).tiny)
        alpha = jnp.where(best >= 0.0, jnp.maximum(alpha, zero), zero)
        return a + alpha * s

    a = jax.lax.fori_loop(0, iterations, newton_step, a)
    jar, act = rows(a)
    force = jnp.where(act, -d_efc * jar, zero)
    qs_ref[...] = qs
    qacc_ref[...] = a
    force_ref[...] = force
    qfrc_ref[...] = jnp.sum(jac() * force[:, None], axis=0)
