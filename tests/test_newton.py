"""The fixed-work Newton solver's exact line search (`endojax.sim.newton.exact_step`) against a dense grid, and its
Pallas kernel (`endojax.sim.newton_pallas`, run by Pallas's interpreter on the CPU) against its XLA iterations.

The whole solver against MJX's, on a wire pushed round a bend, is in tests/test_contact.py (it shares that
file's compiled physics).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.sim import newton, newton_pallas


def _line_cost(alpha, jar, jv, d_efc, eq, g0, c0):
    """The cost along the search direction, up to a constant, at step lengths alpha (n,) (numpy, float64)."""
    r = jar[None, :] + alpha[:, None] * jv[None, :]
    act = eq[None, :] | (r < 0.0)
    return g0 * alpha + 0.5 * c0 * alpha**2 + 0.5 * np.sum(np.where(act, d_efc * r * r, 0.0), axis=1)


def _instances(n, nefc, seed):
    rng = np.random.default_rng(seed)
    for i in range(n):
        jar = rng.normal(size=nefc) * rng.choice([0.1, 1.0, 10.0])
        jv = rng.normal(size=nefc)
        jv[rng.random(nefc) < 0.2] = 0.0  # rows the direction does not move
        d_efc = 10.0 ** rng.uniform(-2, 3, size=nefc)
        eq = rng.random(nefc) < (0.2 if i % 2 else 0.0)
        c0 = 10.0 ** rng.uniform(-2, 1)
        g0 = -abs(rng.normal()) * 10.0 if i % 5 else abs(rng.normal())  # a few ascent directions
        yield jar, jv, d_efc, eq, g0, c0


def test_exact_step_minimises_the_piecewise_quadratic_along_the_line():
    step = jax.jit(newton.exact_step)
    grid = np.concatenate([np.linspace(0.0, 1.0, 20001), np.linspace(1.0, 50.0, 20001)])
    n_interior = 0
    for jar, jv, d_efc, eq, g0, c0 in _instances(60, 12, 0):
        with jax.enable_x64():
            alpha = float(step(jnp.asarray(jar), jnp.asarray(jv), jnp.asarray(d_efc), jnp.asarray(eq),
                               jnp.float64(g0), jnp.float64(c0)))
        f = _line_cost(grid, jar, jv, d_efc, eq, g0, c0)
        f_alpha = _line_cost(np.array([alpha]), jar, jv, d_efc, eq, g0, c0)[0]
        # no grid point is lower (up to the grid's resolution: the cost is C1, so a grid point near the
        # minimiser is within O(h^2) of it)
        scale = max(1.0, abs(f.min()))
        assert f_alpha <= f.min() + 1e-6 * scale, (alpha, grid[np.argmin(f)])
        assert alpha >= 0.0
        if g0 > 0 and not np.any(eq) and np.all(np.where(jar < 0, jv * jar, 0.0) >= 0):
            assert alpha == 0.0  # the start's slope is positive: no descent along s
        n_interior += alpha > 0.0
    assert n_interior >= 30  # the case the line search is for is exercised (35 of the 60 with this seed)


def test_exact_step_is_one_newton_step_for_a_fixed_active_set():
    # All rows active at 0 and staying active: the line is one quadratic, minimised at -f'(0) / f''.
    jar = np.array([-1.0, -2.0, -0.5])
    jv = np.array([-0.1, 0.2, -0.3])  # row 1 reaches 0 at alpha = 10, far beyond the minimiser
    d_efc = np.array([1.0, 2.0, 3.0])
    g0, c0 = -4.0, 2.0
    slope0 = g0 + np.sum(d_efc * jv * jar)
    curv = c0 + np.sum(d_efc * jv * jv)
    alpha = float(newton.exact_step(jnp.asarray(jar), jnp.asarray(jv), jnp.asarray(d_efc), jnp.zeros(3, bool),
                                    jnp.asarray(g0), jnp.asarray(c0)))
    assert 0.0 < -slope0 / curv < 10.0
    np.testing.assert_allclose(alpha, -slope0 / curv, rtol=1e-6)


def _problems(batch, nv, nefc, seed):
    """Random solve inputs (float32): SPD mass (batch, nv, nv), Jacobians (batch, nefc, nv), D, aref, qfrc, warm."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(batch, nv, nv))
    mass = a @ a.transpose(0, 2, 1) / nv + np.eye(nv)
    jac = rng.normal(size=(batch, nefc, nv))
    d_efc = 10.0 ** rng.uniform(-1, 1, size=(batch, nefc))
    aref = rng.normal(size=(batch, nefc)) * 3.0
    fs, warm = rng.normal(size=(batch, nv)), rng.normal(size=(batch, nv))
    return [jnp.asarray(x, jnp.float32) for x in (mass, jac, d_efc, aref, fs, warm)]


# the 10-segment wire's size (nv 29, nefc 57), a row count one short of a power of two (the kernel's padding then
# is the single empty row that stands for the line search's start), one at it (padded to twice), a tiny problem
# (and each linear solve, and the line search's table whole or in blocks)
@pytest.mark.parametrize("nv,nefc,ne,warmstart,linear,chunk,reload", [
    (29, 57, 1, True, "gauss_jordan", 16, False), (29, 57, 1, True, "cholesky", 0, True),
    (20, 63, 0, False, "gauss_jordan", 8, True), (16, 64, 3, True, "cholesky", 16, False),
    (3, 5, 2, True, "gauss_jordan", 16, False)])
def test_pallas_kernel_solves_as_the_xla_solve(nv, nefc, ne, warmstart, linear, chunk, reload):
    x = _problems(6, nv, nefc, seed=nefc)
    with jax.default_matmul_precision("highest"):
        want = jax.jit(jax.vmap(lambda *a: newton.solve_arrays(*a[:4], ne, *a[4:], 5, warmstart)))(*x)
        got = jax.jit(jax.vmap(lambda *a: newton_pallas.solve(*a[:4], ne, *a[4:], 5, warmstart, linear=linear,
                                                              line_chunk=chunk, reload=reload)))(*x)
    assert np.abs(np.asarray(want[1] - want[0])).max() > 0.1  # the constraints moved qacc off qacc_smooth
    assert np.asarray(want[2]).max() > 0.0  # rows push
    for w, g in zip(want, got):  # qacc_smooth, qacc, efc_force, qfrc_constraint: float32 rounding apart
        w, g = np.asarray(w), np.asarray(g)
        np.testing.assert_allclose(g, w, atol=2e-5 * max(1.0, np.abs(w).max()))


@pytest.mark.parametrize("linear,chunk,reload", [("gauss_jordan", 16, False), ("cholesky", 0, True)])
def test_pallas_kernel_lowers_to_triton_for_a_gpu(linear, chunk, reload):
    # CI has no GPU: lowering the kernel for CUDA (Pallas's Triton lowering runs on the CPU) catches an operation
    # Triton cannot take, which the interpreter would run happily. (Compiling it to PTX needs the GPU.)
    x = _problems(4, 29, 57, seed=0)
    solve = functools.partial(newton_pallas.solve, ne=1, iterations=3, linear=linear, line_chunk=chunk,
                              reload=reload, interpret=False)
    fn = jax.vmap(lambda m, j, d, r, f, w: solve(m, j, d, r, fs=f, warm=w))
    text = jax.jit(fn).trace(*x).lower(lowering_platforms=("cuda",)).as_text()
    calls = [line for line in text.splitlines() if "__gpu$xla.gpu.triton" in line]
    assert len(calls) == 1 and "grid_x = 4" in calls[0]  # one kernel, one program per environment


def _sphere_on_plane():
    import mujoco
    from mujoco import mjx

    xml = ('<mujoco><option cone="pyramidal"/><worldbody><geom type="plane" size="1 1 1"/><body pos="0 0 0.05">'
           '<freejoint/><geom type="sphere" size="0.1"/></body></worldbody></mujoco>')
    m = mjx.put_model(mujoco.MjModel.from_xml_string(xml))
    return m, mjx.make_data(m)


def test_the_solve_with_the_pallas_kernel_matches_the_xla_solve():
    from mujoco import mjx

    m, d = _sphere_on_plane()
    d = jax.jit(mjx.forward)(m, d.replace(qvel=jnp.array([0.3, -0.2, -1.0, 0.5, 0.1, 0.0])))
    assert d._impl.efc_J.shape[0] > 0
    want = jax.jit(lambda d: newton.solve(m, d, 4, "xla"))(d)
    got = jax.jit(lambda d: newton.solve(m, d, 4, "pallas"))(d)
    assert float(jnp.max(want._impl.efc_force)) > 0.0  # the plane pushes
    for name in ("qacc", "qfrc_constraint", "_impl.efc_force"):  # float32 rounding, relative to the largest entry
        w, g = (np.asarray(functools.reduce(getattr, name.split("."), x)) for x in (want, got))
        np.testing.assert_allclose(g, w, atol=1e-5 * np.abs(w).max())
    with pytest.raises(ValueError, match="kernel"):
        newton.solve(m, d, 4, "triton")


@pytest.mark.parametrize("kernel", newton.KERNELS)
def test_every_matrix_product_of_the_solve_is_traced_at_full_precision(kernel):
    # GPUs default to TF32 for float32 products. In TF32 the residuals J a - aref misplace the rows' switches: on an
    # H200 a fifth of the env steps failed (session 34). The lowered solve must ask for HIGHEST on every dot (the
    # Pallas kernel's own product too: on the CPU the interpreter lowers it among the others).
    m, d = _sphere_on_plane()
    assert d._impl.efc_J.shape[0] > 0  # the sphere-plane pair's pyramid rows
    text = jax.jit(lambda d: newton.solve(m, d, 2, kernel)).lower(d).as_text()
    dots = [line for line in text.splitlines() if "dot_general" in line]
    assert dots
    low = [line.strip()[:160] for line in dots if "precision = [HIGHEST, HIGHEST]" not in line]
    assert not low, f"{len(low)} of {len(dots)} products below full precision, e.g. {low[0]}"
