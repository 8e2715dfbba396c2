"""NMPC solver and the refined (decoupled) policy: optimality, constraints, warm start, lambda = 0,
gradients against finite differences, and jit / vmap in a closed loop."""

import dataclasses
import functools

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.control import kinematic as K
from endojax.control import nmpc
from endojax.control.projection import project
from endojax.control.refine import init_carry, refine, reset_warm_start


@pytest.fixture(autouse=True, scope="module")
def _x64():
    with jax.enable_x64(True):
        yield


# A small horizon keeps compile time low; the default (H = 20) is exercised in the constraint test.
SMALL = nmpc.default_config(horizon=10)


@functools.lru_cache(maxsize=None)
def _solver(config):
    return jax.jit(jax.vmap(lambda x0, u, xr, p, w, ws: nmpc.solve(config, x0, u, xr, p, ws, w)))


@functools.lru_cache(maxsize=None)
def _reference(h, dt, v):
    return jax.jit(jax.vmap(lambda x0, p: K.reference_trajectory(x0, p, h, dt, v)))


def _weights(config, n, **kw):
    w = nmpc.cost_weights(config, jnp.float64)._replace(**{k: jnp.asarray(v, jnp.float64) for k, v in kw.items()})
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), w)


def _cold(config, n):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), nmpc.cold_start(config, jnp.float64))


def _solve(config, x0, u_rl, path, weights=None, warm=None, x_ref=None):
    n = x0.shape[0]
    if x_ref is None:
        x_ref = _reference(config.horizon, config.dt_s, config.v_ref_mm_s)(x0, path)
    weights = _weights(config, n) if weights is None else weights
    warm = _cold(config, n) if warm is None else warm
    return _solver(config)(x0, u_rl, x_ref, path, weights, warm), x_ref


def _arc_paths(rng, n, m=25, ds=3.0):
    """(n, m, 2) smooth random centrelines (turning radius >= 12 mm)."""
    out = []
    for _ in range(n):
        curv = np.interp(np.linspace(0, 1, m - 1), [0, 0.5, 1], rng.uniform(-0.08, 0.08, 3))
        heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(curv[:-1] * ds)])
        steps = ds * np.stack([np.cos(heading), np.sin(heading)], -1)
        out.append(np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)]) + rng.uniform(-20, 20, 2))
    return np.asarray(out)


def _on_path_states(rng, paths):
    """Tips near the start of each path, moving along it (feasible for d_C by construction)."""
    x0 = []
    for p in paths:
        j = int(rng.integers(1, 4))
        t = (p[j + 1] - p[j]) / np.linalg.norm(p[j + 1] - p[j])
        pos = p[j] + rng.uniform(-0.5, 0.5) * np.array([-t[1], t[0]])
        th = np.arctan2(t[1], t[0]) + rng.uniform(-0.2, 0.2)
        speed = rng.uniform(0.0, 15.0)
        x0.append([pos[0], pos[1], speed * t[0], speed * t[1], th])
    return np.asarray(x0)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="smoothing"):
        nmpc.default_config(smoothing=1.0)
    with pytest.raises(ValueError, match="v_min_mm_s"):
        nmpc.default_config(v_min_mm_s=5.0)
    with pytest.raises(ValueError, match="lambda_mpc"):
        nmpc.default_config(lambda_mpc=1.5)
    with pytest.raises(ValueError, match="starts"):
        nmpc.default_config(starts=("nowhere",))
    with pytest.raises(ValueError, match="tip_heading"):
        nmpc.default_config(tip_heading="knee")
    with pytest.raises(ValueError, match=r"x_ref \(11, 5\)"):
        nmpc.solve(SMALL, jnp.zeros(5), jnp.zeros(2), jnp.zeros((21, 5)), jnp.zeros((4, 2)))


def test_unconstrained_quadratic_case_matches_least_squares():
    # omega fixed to 0 by its box keeps theta = theta_0, so the states are affine in v and the cost is a
    # convex quadratic; d_max is huge and the optimum is inside the v box: the solution is linear LS.
    cfg = SMALL.replace(omega_min_rad_s=0.0, omega_max_rad_s=0.0, d_max_mm=1e4, v_min_mm_s=-100.0, v_max_mm_s=100.0,
                        outer_iterations=2, homotopy_rounds=0, inner_iterations=4, starts=())
    rng = np.random.default_rng(0)
    n = 4
    paths = np.stack([np.stack([np.linspace(0, 60, 13), np.zeros(13)], -1)] * n)
    x0 = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1, 1, n), rng.uniform(0, 10, n), rng.uniform(-2, 2, n),
                   rng.uniform(-0.3, 0.3, n)], -1)
    u_rl = np.stack([rng.uniform(0, 30, n), np.zeros(n)], -1)
    lam = rng.uniform(0.2, 0.8, n)
    w = _weights(cfg, n)._replace(lambda_mpc=jnp.asarray(lam))
    sol, x_ref = _solve(cfg, jnp.asarray(x0), jnp.asarray(u_rl), jnp.asarray(paths), w)
    mats = K.rollout_matrices(cfg.horizon, cfg.dt_s, cfg.smoothing)
    h = cfg.horizon
    for i in range(n):
        wi = jax.tree.map(lambda a: a[i], w)
        sw = np.asarray(nmpc._state_weights(cfg, wi))  # (H, 5)
        lin = lambda v: K.rollout_closed_form(jnp.asarray(x0[i]), jnp.stack([v, jnp.zeros(h)], -1), mats)[1:]  # noqa: E731
        c = np.asarray(lin(jnp.zeros(h))) - np.asarray(x_ref[i, 1:])
        B = np.asarray(jax.jacfwd(lin)(jnp.zeros(h)))  # (H, 5, H)
        rv = (1 - lam[i]) * cfg.r_v_s2_per_mm2
        A = np.einsum("ks,ksj,ksl->jl", sw, B, B) + rv * np.eye(h)
        b = -np.einsum("ks,ksj,ks->j", sw, B, c) + rv * u_rl[i, 0]
        v_star = np.linalg.solve(A, b)
        assert np.all(np.abs(v_star) < 100.0)  # interior optimum, as the set-up intends
        np.testing.assert_allclose(np.asarray(sol.u[i, :, 0]), v_star, atol=1e-3 * 35.0)
        j_star, _ = nmpc.objective(cfg, jnp.stack([jnp.asarray(v_star), jnp.zeros(h)], -1), jnp.asarray(x0[i]),
                                   jnp.asarray(u_rl[i]), x_ref[i], wi)
        assert float(sol.cost[i]) <= float(j_star) * (1 + 1e-5) + 1e-9
    assert np.all(np.asarray(sol.u[:, :, 1]) == 0.0)


def test_constraints_hold_on_random_instances_default_horizon():
    cfg = nmpc.default_config()  # H = 20
    rng = np.random.default_rng(1)
    n = 24
    paths = _arc_paths(rng, n)
    x0 = _on_path_states(rng, paths)
    u_rl = rng.uniform([-45.0, -4.0], [45.0, 4.0], (n, 2))  # many outside the box or the curvature set
    sol, x_ref = _solve(cfg, jnp.asarray(x0), jnp.asarray(u_rl), jnp.asarray(paths))
    u = np.asarray(sol.u)
    assert u.shape == (n, 20, 2) and sol.x.shape == (n, 21, 5)
    assert np.all(u >= cfg.u_min - 1e-9) and np.all(u <= cfg.u_max + 1e-9)
    curv = np.abs(u[..., 1]) - cfg.kappa_max_rad_mm * (np.abs(u[..., 0]) + cfg.eps_mm_s)
    assert curv.max() <= 1e-9
    # d_C at x_2..x_H, recomputed independently of the solver's own diagnostics.
    d = np.asarray(jax.vmap(K.distance_to_polyline)(sol.x[:, 2:, :2], jnp.asarray(paths)))
    assert d.max() <= cfg.d_max_mm * (1 + 1e-3)
    np.testing.assert_allclose(np.asarray(sol.d_violation_mm), np.maximum(d - cfg.d_max_mm, 0).max(1), atol=1e-9)
    # The constraint matters: repeating the projected intent would leave the tube in many instances.
    up = project(jnp.asarray(u_rl), cfg.u_min, cfg.u_max, cfg.kappa_max_rad_mm, cfg.eps_mm_s)
    mats = K.rollout_matrices(cfg.horizon, cfg.dt_s, cfg.smoothing)
    xs = jax.vmap(lambda a, b: K.rollout_closed_form(a, jnp.broadcast_to(b, (20, 2)), mats))(jnp.asarray(x0), up)
    d_naive = np.asarray(jax.vmap(K.distance_to_polyline)(xs[:, 2:, :2], jnp.asarray(paths))).max(1)
    assert np.mean(d_naive > cfg.d_max_mm) > 0.3


def test_named_configs_and_fast_config_constraints_hold():
    assert nmpc.named_config("accurate") == nmpc.default_config()
    fast = nmpc.named_config("fast")
    assert fast == nmpc.NMPCConfig.fast() and fast.starts == () and fast.homotopy_rounds == 0
    with pytest.raises(ValueError, match="unknown configuration"):
        nmpc.named_config("slow")
    # The fast settings keep the control constraints exact (projection) and, on a short receding-horizon
    # run warm-started from its own shifted solutions, the tip in the tube.
    rng = np.random.default_rng(4)
    n = 8
    paths = _arc_paths(rng, n)
    x = jnp.asarray(_on_path_states(rng, paths))
    u_rl = jnp.asarray(rng.uniform([-45.0, -4.0], [45.0, 4.0], (n, 2)))
    warm = _cold(fast, n)
    for _ in range(4):
        sol, _ = _solve(fast, x, u_rl, jnp.asarray(paths), warm=warm)
        u = np.asarray(sol.u)
        assert np.all(u >= fast.u_min - 1e-9) and np.all(u <= fast.u_max + 1e-9)
        curv = np.abs(u[..., 1]) - fast.kappa_max_rad_mm * (np.abs(u[..., 0]) + fast.eps_mm_s)
        assert curv.max() <= 1e-9
        d = np.asarray(jax.vmap(K.distance_to_polyline)(sol.x[:, 2:, :2], jnp.asarray(paths)))
        assert d.max() <= fast.d_max_mm * (1 + 1e-3)
        x = K.step(x, sol.u[:, 0], fast.dt_s, fast.smoothing)
        warm = jax.vmap(nmpc.shift)(sol)


def test_keep_starts_prunes_after_the_homotopy_rounds():
    # keep_starts = 2: all starts through the homotopy rounds, the best two after; constraints still
    # exact, and the reported start is one of the original starts (or the braking fallback).
    cfg = SMALL.replace(keep_starts=2, outer_iterations=4, homotopy_rounds=1)
    rng = np.random.default_rng(6)
    n = 8
    paths = _arc_paths(rng, n)
    x0 = _on_path_states(rng, paths)
    u_rl = rng.uniform([-45.0, -4.0], [45.0, 4.0], (n, 2))
    sol, _ = _solve(cfg, jnp.asarray(x0), jnp.asarray(u_rl), jnp.asarray(paths))
    u = np.asarray(sol.u)
    assert np.all(u >= cfg.u_min - 1e-9) and np.all(u <= cfg.u_max + 1e-9)
    assert (np.abs(u[..., 1]) - cfg.kappa_max_rad_mm * (np.abs(u[..., 0]) + cfg.eps_mm_s)).max() <= 1e-9
    assert np.all(np.asarray(sol.start) >= 0) and np.all(np.asarray(sol.start) <= 1 + len(cfg.starts))
    d = np.asarray(jax.vmap(K.distance_to_polyline)(sol.x[:, 2:, :2], jnp.asarray(paths)))
    assert d.max() <= cfg.d_max_mm * (1 + 1e-3)


@pytest.mark.parametrize("model", ["jacobian", "structured"])
@pytest.mark.parametrize("gain", [1.0, -0.3])  # the method's heading model, and a J-tip's (rotation turns it back)
def test_gauss_newton_model_matches_the_residual_jacobian(gain, model):
    # Both O(H^2) models equal J^T J (+ the AL rows) built from jax.jacfwd of the residuals.
    cfg = SMALL.replace(gauss_newton=model)
    with pytest.raises(ValueError, match="gauss_newton"):
        SMALL.replace(gauss_newton="exact")
    h = cfg.horizon
    rng = np.random.default_rng(5)
    path = jnp.asarray(_arc_paths(rng, 1)[0])
    x0 = jnp.asarray(_on_path_states(rng, path[None])[0])
    x_ref = K.reference_trajectory(x0, path, h, cfg.dt_s, cfg.v_ref_mm_s)
    w = nmpc.cost_weights(cfg, jnp.float64)._replace(lambda_mpc=jnp.asarray(0.4),
                                                     q=jnp.asarray([0.04, 0.03, 1e-3, 2e-3, 1.0]))
    mats = K.rollout_matrices(h, cfg.dt_s, cfg.smoothing)
    d = nmpc._Data(x0, jnp.asarray([20.0, 0.5]), x_ref, K.polyline_segments(path), nmpc._state_weights(cfg, w),
                   (1 - w.lambda_mpc) * w.r, w.r, jnp.full((h - 1,), cfg.d_max_mm * (1 - cfg.d_backoff)),
                   jnp.asarray(gain))
    # Around the centreline-following controls, so that the tip leaves the tube late in the horizon.
    u = nmpc.reference_controls(cfg, x0, x_ref, gain) + jnp.asarray(rng.normal(size=(h, 2)) * [3.0, 0.3])
    mu = jnp.where(jnp.arange(h - 1) % 2 == 0, 3.0, 0.0)
    rho = jnp.full((h - 1,), 10.0)
    grad, hess, metric = jax.jit(lambda d, u, mu, rho: nmpc._gauss_newton(cfg, mats, d, u, mu, rho))(d, u, mu, rho)

    def res(flat):
        comps = nmpc._predict(mats, d, flat.reshape(h, 2))
        e = jnp.stack([comps[i][1:] - x_ref[1:, i] for i in range(5)], -1)
        return jnp.concatenate([(jnp.sqrt(2 * d.sw) * e).reshape(-1),
                                (jnp.sqrt(2 * d.rw) * (flat.reshape(h, 2) - d.u_rl)).reshape(-1)])

    gfun = lambda flat: nmpc._dist_residual(cfg, d, nmpc._predict(mats, d, flat.reshape(h, 2)))  # noqa: E731
    flat = u.reshape(-1)
    jr, g, jg = jax.jit(lambda f: (jax.jacfwd(res)(f), gfun(f), jax.jacfwd(gfun)(f)))(flat)
    active = mu + rho * g > 0
    near = active | (g >= nmpc._G_NEAR)
    assert 0 < int(active.sum()) < h - 1 and int(near.sum()) > int(active.sum())  # all three kinds of row
    wn = jnp.where(near, jnp.where(active, rho, jnp.minimum(rho, cfg.near_rho)), 0.0)
    want = jr.T @ jr + jg.T @ (wn[:, None] * jg)
    dg = jnp.diagonal(want)
    want = want + jnp.diag(cfg.damping * dg + 1e-9 * dg.max() + 1e-12)
    np.testing.assert_allclose(np.asarray(hess), np.asarray(want), rtol=1e-10, atol=1e-12 * float(jnp.abs(want).max()))
    al_grad = jax.jit(jax.grad(lambda f: nmpc._al(cfg, mats, d, f.reshape(h, 2), mu, rho)))(flat)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(al_grad), rtol=1e-10, atol=1e-12)
    # Gershgorin: the diagonal metric majorises the model, D - H is positive semidefinite.
    assert float(jnp.linalg.eigvalsh(jnp.diag(metric.reshape(-1)) - hess).min()) >= -1e-9 * float(metric.max())


def test_lambda_zero_returns_the_projected_intent():
    rng = np.random.default_rng(2)
    n = 8  # batch and path sizes shared with the warm-start test: one compiled solver
    paths = np.stack([np.stack([np.linspace(-60, 60, 25), np.zeros(25)], -1)] * n)
    x0 = np.stack([rng.uniform(0, 5, n), rng.uniform(-0.3, 0.3, n), rng.uniform(0, 5, n), np.zeros(n), np.zeros(n)], -1)
    # Slow and turning (curvature binds), too fast either way (box binds), or already admissible.
    u_rl = np.array([[0.5, 1.0], [-0.8, -0.9], [50.0, 0.0], [-45.0, 0.0], [10.0, 0.05], [0.2, -0.6],
                     [3.0, 0.5], [-20.0, 0.1]])
    r = np.array([SMALL.r_v_s2_per_mm2, SMALL.r_omega_s2_per_rad2])
    want = np.asarray(project(jnp.asarray(u_rl), SMALL.u_min, SMALL.u_max, SMALL.kappa_max_rad_mm,
                              SMALL.eps_mm_s, jnp.asarray(r)))
    # Premise: repeating the projected intent keeps d_C <= d_max, so only the control set acts.
    mats = K.rollout_matrices(SMALL.horizon, SMALL.dt_s, SMALL.smoothing)
    xs = jax.vmap(lambda a, b: K.rollout_closed_form(a, jnp.broadcast_to(b, (10, 2)), mats))(jnp.asarray(x0),
                                                                                           jnp.asarray(want))
    assert float(jnp.max(K.distance_to_polyline(xs[:, 2:, :2], jnp.asarray(paths[0])))) < SMALL.d_max_mm
    sol, _ = _solve(SMALL, jnp.asarray(x0), jnp.asarray(u_rl), jnp.asarray(paths), _weights(SMALL, n, lambda_mpc=0.0))
    np.testing.assert_allclose(np.asarray(sol.u), np.broadcast_to(want[:, None], (n, 10, 2)), atol=1e-7)
    moved = np.abs(want - u_rl).max(axis=1)
    assert moved.min() < 1e-12 and np.sum(moved > 0.1) >= 4


def test_warm_start_lowers_the_cost_at_fixed_iterations():
    # One iteration, without the fallback candidates and the feasible polish of the selection (they
    # would make up for part of the cold start's missing iterations: this compares the iterations).
    short = SMALL.replace(outer_iterations=1, inner_iterations=1, homotopy_rounds=0, starts=(), fallback_scales=(),
                          polish_iterations=0)
    rng = np.random.default_rng(3)
    n = 8
    paths = _arc_paths(rng, n)
    x0 = _on_path_states(rng, paths)
    u_rl = np.stack([rng.uniform(5, 30, n), rng.uniform(-1.5, 1.5, n)], -1)
    sol, _ = _solve(SMALL, jnp.asarray(x0), jnp.asarray(u_rl), jnp.asarray(paths))
    # Receding horizon: execute u_0 on the model, then solve the next problem cold and warm.
    x1 = K.step(jnp.asarray(x0), sol.u[:, 0], SMALL.dt_s, SMALL.smoothing)
    warm = jax.vmap(nmpc.shift)(sol)
    cold_sol, _ = _solve(short, x1, jnp.asarray(u_rl), jnp.asarray(paths))
    warm_sol, _ = _solve(short, x1, jnp.asarray(u_rl), jnp.asarray(paths), warm=warm)
    c, w = np.asarray(cold_sol.cost), np.asarray(warm_sol.cost)
    assert np.mean(w) < 0.8 * np.mean(c) and np.mean(w < c) >= 0.75


def test_gradients_of_u0_match_finite_differences():
    # The differentiable core (homotopy, augmented-Lagrangian Newton iterations, line search) from one
    # start: the candidate selection after it (extra starts, fallbacks, polish) is piecewise constant
    # in the inputs, and reverse mode through all of it took this test from 68 s to 110 s on the 2-core CPU.
    cfg = SMALL.replace(outer_iterations=3, inner_iterations=2, homotopy_rounds=1, starts=("reference",),
                        fallback_scales=(), polish_iterations=0)
    path = jnp.stack([jnp.linspace(0.0, 40.0, 11), 2.0 * jnp.sin(jnp.linspace(0.0, 2.0, 11))], -1)
    x0 = jnp.array([1.0, 0.4, 8.0, 1.0, 0.15])
    u_rl = jnp.array([18.0, 1.1])
    flat_w, unflat = jax.flatten_util.ravel_pytree(
        nmpc.cost_weights(cfg, jnp.float64)._replace(lambda_mpc=jnp.asarray(0.3)))
    w0 = unflat(flat_w)  # the leaf types of unflat(v) below, so that the jitted loss compiles once
    c = jnp.array([1.0, 7.0])

    def loss(u_rl, x0, w):
        x_ref = K.reference_trajectory(x0, path, cfg.horizon, cfg.dt_s, cfg.v_ref_mm_s)
        return jnp.dot(c, nmpc.solve(cfg, x0, u_rl, x_ref, path, None, w).u[0])

    # One compiled program for both: the finite differences read its value (a separate jit of `loss` was
    # a second compile of the forward solve, ~7 s on the 2-core CPU; a call of this one costs ~20 ms).
    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    f = lambda u_rl, x0, w: value_and_grad(u_rl, x0, w)[0]
    _, grads = value_and_grad(u_rl, x0, w0)
    cases = [("u_rl", u_rl, lambda v: f(v, x0, w0), grads[0]),
             ("x0", x0, lambda v: f(u_rl, v, w0), grads[1]),
             ("weights", flat_w, lambda v: f(u_rl, x0, unflat(v)), jax.flatten_util.ravel_pytree(grads[2])[0])]
    h = 1e-6
    for name, base, fn, g in cases:
        fd = np.array([(fn(base.at[i].add(h)) - fn(base.at[i].add(-h))) / (2 * h) for i in range(base.shape[0])])
        g = np.asarray(g)
        assert np.any(np.abs(g) > 1e-3), name  # a non-trivial sensitivity is being checked
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6 * (1 + np.abs(fd).max()), err_msg=name)


# ----------------------------------------------------------------------------- refine


def _intent_policy(obs, carry):
    """A stand-in policy: a fixed intent that turns away from the path, and a step counter carry."""
    u = jnp.broadcast_to(jnp.array([25.0, 1.6]), obs.shape[:-1] + (2,))
    return u, carry + 1


def test_refine_closed_loop_keeps_the_tip_in_the_tube():
    cfg = SMALL
    act = refine(_intent_policy, cfg)
    n, steps = 4, 20
    path = jnp.stack([jnp.linspace(0.0, 150.0, 31), jnp.zeros(31)], -1)  # shared (M, 2) path
    x0 = jnp.stack([jnp.zeros(n), jnp.linspace(-0.5, 0.5, n), jnp.full(n, 5.0), jnp.zeros(n), jnp.zeros(n)], -1)

    @jax.jit
    def rollout(x0):
        carry = init_carry(jnp.zeros(n, jnp.int32), cfg, (n,), jnp.float64)

        def body(c, _):
            x, carry = c
            u, carry, info = act(jnp.zeros((n, 3)), carry, x, path)
            x = K.step(x, u, cfg.dt_s, cfg.smoothing)  # the kinematic model as the plant
            return (x, carry), (x, info)

        (_, carry), (xs, infos) = jax.lax.scan(body, (x0, carry), None, length=steps)
        return carry, xs, infos

    carry, xs, infos = rollout(x0)
    assert xs.shape == (steps, n, 5) and infos.u_exec.shape == (steps, n, 2)
    assert np.all(np.asarray(carry.policy) == steps) and bool(jnp.all(carry.warm.valid))
    d = np.asarray(K.distance_to_polyline(xs[:, :, :2], path))
    assert d.max() <= cfg.d_max_mm * (1 + 1e-3)  # the intent alone circles out of the tube
    np.testing.assert_allclose(np.asarray(infos.intervention), np.abs(np.asarray(infos.u_exec - infos.u_rl)))
    assert float(jnp.mean(infos.intervention_norm)) > 0.05
    assert np.all(np.asarray(infos.box_violation) <= 1e-9)
    assert np.all(np.asarray(infos.curvature_violation_rad_s) <= 1e-9)
    assert np.all(np.asarray(xs[-1, :, 0]) > 20.0)  # and it still advances along the path
    # Without refinement the same intent leaves the tube.
    x = x0
    for _ in range(steps):
        x = K.step(x, jnp.broadcast_to(jnp.array([25.0, 1.6]), (n, 2)), cfg.dt_s, cfg.smoothing)
    assert float(jnp.max(K.distance_to_polyline(x[:, :2], path))) > 3 * cfg.d_max_mm
    reset = reset_warm_start(carry, jnp.array([True, False, False, True]))
    np.testing.assert_array_equal(np.asarray(reset.warm.valid), [False, True, True, False])


def test_refine_unbatched_policy_and_shape_errors():
    act = jax.jit(refine(_intent_policy, SMALL))
    carry = init_carry(jnp.zeros((), jnp.int32), SMALL, (), jnp.float64)
    path = jnp.stack([jnp.linspace(0.0, 60.0, 13), jnp.zeros(13)], -1)
    u, carry, info = act(jnp.zeros(3), carry, jnp.array([0.0, 0.0, 5.0, 0.0, 0.0]), path)
    assert u.shape == (2,) and info.plan_xy.shape == (11, 2) and int(carry.policy) == 1
    with pytest.raises(ValueError, match="tip_state must be"):
        act(jnp.zeros(3), carry, jnp.zeros(4), path)


# The evaluation's quick NMPC (endojax.evaluation: horizon 8, 1 + 2 AL rounds of 10 iterations,
# d_max 12 mm, no retraction) and a start like the env's reset: the J-tip 10.9 mm off the centreline
# (0.9 d_max), at rest, heading 1.33 rad away from it. There the AL ends outside the tube from
# every start, and braking (u = 0) was the only feasible candidate: the refined action was u = 0
# for every lambda and intent (tests/test_evaluation.py::test_lane_semantics caught it in the env).
NEAR_WALL = nmpc.default_config(horizon=8, outer_iterations=2, inner_iterations=10, homotopy_rounds=1,
                                homotopy_iterations=10, d_max_mm=12.0, v_min_mm_s=0.0)


@functools.lru_cache(maxsize=None)
def _near_wall_step():
    cfg = NEAR_WALL
    path = jnp.stack([jnp.linspace(0.0, 120.0, 41), jnp.zeros(41)], -1)

    @jax.jit
    def step(x0, u_rl, lam, gain):  # gain: the heading gain g, always passed (one compiled program)
        w = nmpc.cost_weights(cfg, jnp.float64)._replace(lambda_mpc=lam)
        act = refine(lambda obs, c: (u_rl, c), cfg, w)
        u, _, info = act(jnp.zeros(1), init_carry((), cfg, (), jnp.float64), x0, path, gain)
        x_ref = K.reference_trajectory(x0, path, cfg.horizon, cfg.dt_s, cfg.v_ref_mm_s)
        sol = nmpc.solve(cfg, x0, u_rl, x_ref, path, None, w, gain)
        return u, info, sol.u, x_ref

    @jax.jit
    def cost(u, x0, u_rl, x_ref, lam):
        return nmpc.objective(cfg, u, x0, u_rl, x_ref, nmpc.cost_weights(cfg, jnp.float64)._replace(lambda_mpc=lam))[0]

    return step, cost, path


@pytest.mark.parametrize("offset_mm", [10.9, 12.5])  # near the bound (feasible), and beyond it (infeasible)
def test_refined_action_depends_on_lambda_near_the_tube_boundary(offset_mm):
    cfg = NEAR_WALL
    step, cost, path = _near_wall_step()
    x0 = jnp.asarray([20.0, offset_mm, 0.0, 0.0, 1.33])
    u_rl = jnp.asarray([30.0, -2.0])
    braking_d = offset_mm  # at rest: stopping leaves the tip where it is
    out = {lam: step(x0, u_rl, lam, 1.0) for lam in (0.1, 1.0)}
    zero = jnp.zeros((cfg.horizon, 2))
    for lam, (u, info, plan, x_ref) in out.items():
        assert float(info.box_violation) <= 1e-9 and float(info.curvature_violation_rad_s) <= 1e-9
        d = np.asarray(K.distance_to_polyline(info.plan_xy, path))[2:]  # x_2.. (x_1 is fixed)
        np.testing.assert_allclose(float(info.d_violation_mm), max(0.0, d.max() - cfg.d_max_mm), atol=1e-9)
        # Inside the tube, or (infeasible start) no farther out than braking leaves it.
        assert d.max() <= max(cfg.d_max_mm, braking_d) + 1e-3 * cfg.d_max_mm, lam
        # Better than standing still for its own objective (braking was kept for every lambda).
        assert float(cost(plan, x0, u_rl, x_ref, lam)) < float(cost(zero, x0, u_rl, x_ref, lam)) - 0.1, lam
    # The refined action and the plan depend on lambda (both were u = 0), and the plan at lambda = 1
    # tracks the reference better (lower reference cost) than the plan at lambda = 0.1.
    (u1, i1, p1, xr), (u2, i2, p2, _) = out[0.1], out[1.0]
    assert float(jnp.max(jnp.abs(u1 - u2))) > 5e-3
    assert float(jnp.max(jnp.abs(p1 - p2))) > 1e-1
    assert float(cost(p2, x0, u_rl, xr, 1.0)) < float(cost(p1, x0, u_rl, xr, 1.0))


def test_lumen_heading_stops_the_tube_braking_a_j_tip():
    """A J-tip near the tube's edge pointing away from the axis (as at the env's reset) with a full insertion
    intent, lambda 0: with its own heading the model predicts it leaving the tube, so the NMPC brakes; with
    the centreline's heading (tip_heading="lumen") insertion keeps it at its distance and the intent passes."""
    path = jnp.stack([jnp.linspace(0.0, 120.0, 41), jnp.zeros(41)], -1)
    x0 = jnp.asarray([20.0, 10.9, 0.0, 0.0, 1.33])
    u_rl = jnp.asarray([30.0, 0.0])

    def run(cfg):
        w = nmpc.cost_weights(cfg, jnp.float64)._replace(lambda_mpc=jnp.float64(0.0))
        act = jax.jit(refine(lambda obs, c: (u_rl, c), cfg, w))
        u, _, info = act(jnp.zeros(1), init_carry((), cfg, (), jnp.float64), x0, path)
        return np.asarray(u), info

    u_tip, info_tip = run(NEAR_WALL)
    u_lumen, info_lumen = run(dataclasses.replace(NEAR_WALL, tip_heading="lumen"))
    assert u_tip[0] < 0.5 * 30.0  # braked
    assert u_lumen[0] > 0.95 * 30.0  # the intent, nearly unchanged
    # The lumen plan runs along the axis, inside the tube.
    d = np.asarray(K.distance_to_polyline(info_lumen.plan_xy, path))
    assert d.max() <= NEAR_WALL.d_max_mm * (1 + 1e-3) and float(info_lumen.plan_xy[-1, 0]) > 40.0


def _one_refine(cfg, x0, path, lam):
    """jit(u_RL -> u_exec): one `refine` call at lambda `lam` from tip state x0 on `path` (fresh carry, float64)."""
    w = nmpc.cost_weights(cfg, jnp.float64)._replace(lambda_mpc=jnp.float64(lam))

    @jax.jit
    def run(u_rl):
        act = refine(lambda obs, c: (u_rl, c), cfg, w)
        return act(jnp.zeros(1), init_carry((), cfg, (), jnp.float64), x0, path)[0]

    return run


def test_intent_reference_speed_lets_a_stop_stand():
    """A tip at rest on the axis whose intent stops to turn the J (v = 0), lambda 0.5: the fixed reference
    (35 mm/s along the path) pulls the wire forward, the intent-speed reference (v_ref_mode="intent") keeps the
    stop; with a 20 mm/s intent both insert."""
    path = jnp.stack([jnp.linspace(0.0, 120.0, 41), jnp.zeros(41)], -1)
    x0 = jnp.asarray([20.0, 0.0, 0.0, 0.0, 0.0])
    base = nmpc.NMPCConfig.fast(horizon=5, d_max_mm=12.0, v_min_mm_s=0.0, v_ref_mm_s=35.0, tip_heading="lumen")

    fixed, intent = (_one_refine(c, x0, path, 0.5) for c in (base, dataclasses.replace(base, v_ref_mode="intent")))
    stop, push = jnp.asarray([0.0, 0.8]), jnp.asarray([20.0, 0.0])
    assert float(fixed(stop)[0]) > 5.0  # pulled forward
    assert abs(float(intent(stop)[0])) < 0.5
    assert float(intent(push)[0]) > 15.0 and float(fixed(push)[0]) > 15.0
    with pytest.raises(ValueError, match="v_ref_mode"):
        dataclasses.replace(base, v_ref_mode="adaptive")


def test_intent_reference_heading_lets_a_turn_in_place_through():
    """A tip at rest on the axis whose intent stands and turns the J (v = 0, omega 0.8 rad/s), lambda 0.5, with the
    curvature limit opened (eps 10 mm/s): the path-tangent heading reference pulls the rotation back towards the
    straight path, the intent's heading (heading_ref_mode="intent") lets it through; a straight push is refined
    alike by both."""
    path = jnp.stack([jnp.linspace(0.0, 120.0, 41), jnp.zeros(41)], -1)
    x0 = jnp.asarray([20.0, 0.0, 0.0, 0.0, 0.0])
    base = nmpc.NMPCConfig.fast(horizon=5, d_max_mm=12.0, v_min_mm_s=0.0, v_ref_mm_s=35.0, tip_heading="lumen",
                                v_ref_mode="intent", eps_mm_s=10.0)

    turned = dataclasses.replace(base, heading_ref_mode="intent")
    path_ref, intent_ref = (_one_refine(c, x0, path, 0.5) for c in (base, turned))
    turn, push = jnp.asarray([0.0, 0.8]), jnp.asarray([20.0, 0.0])
    cut, kept = float(path_ref(turn)[1]), float(intent_ref(turn)[1])
    assert cut < 0.2 and kept > 0.75, (cut, kept)  # (measured 0.07 and 0.80)
    np.testing.assert_allclose(np.asarray(intent_ref(push)), np.asarray(path_ref(push)), atol=1e-6)
    with pytest.raises(ValueError, match="heading_ref_mode"):
        dataclasses.replace(base, heading_ref_mode="lumen")


def test_heading_gain_minus_one_solves_the_mirror_image():
    """With g = -1 rotation turns the heading the other way, so the problem mirrored about the (straight)
    centreline is solved by the same controls: checks that g reaches the rollout, the Gauss-Newton model,
    the centreline-following start and the selection alike (every start of the default config)."""
    step, _, path = _near_wall_step()
    x0 = jnp.asarray([20.0, 10.9, 0.0, 0.0, 1.33])
    mirror = jnp.asarray([1.0, -1.0, 1.0, -1.0, -1.0])
    u_rl, lam = jnp.asarray([30.0, -2.0]), 0.3
    u, info, plan, _ = step(x0, u_rl, lam, 1.0)
    u_m, info_m, plan_m, _ = step(x0 * mirror, u_rl, lam, -1.0)
    np.testing.assert_allclose(np.asarray(u_m), np.asarray(u), atol=1e-7)
    np.testing.assert_allclose(np.asarray(plan_m), np.asarray(plan), atol=1e-7)
    np.testing.assert_allclose(np.asarray(info_m.plan_xy), np.asarray(info.plan_xy) * [1.0, -1.0], atol=1e-7)
    # and g = -1 is not g = 1 there (the unmirrored state with the other gain plans differently)
    assert float(jnp.max(jnp.abs(step(x0, u_rl, lam, -1.0)[2] - plan))) > 1e-2


def test_every_matrix_product_of_a_solve_is_traced_at_full_precision():
    # GPUs default to TF32 for float32 products, which misplaces the predicted tip by up to ~0.01 mm (five
    # times the d_C tolerance); the lowered program must ask for HIGHEST on every dot, gradients included.
    cfg = nmpc.NMPCConfig.fast(horizon=8)
    x0 = jnp.asarray([0.0, 0.5, 10.0, 0.0, 0.2], jnp.float32)
    u_rl = jnp.asarray([20.0, 0.5], jnp.float32)
    path = jnp.stack([jnp.linspace(0.0, 60.0, 12), jnp.zeros(12)], axis=1).astype(jnp.float32)
    x_ref = K.reference_trajectory(x0, path, cfg.horizon, cfg.dt_s, cfg.v_ref_mm_s)
    programs = {
        "solve": jax.jit(lambda u: nmpc.solve(cfg, x0, u, x_ref, path).u).lower(u_rl),
        "grad of solve": jax.jit(jax.grad(lambda u: nmpc.solve(cfg, x0, u, x_ref, path).u[0, 0])).lower(u_rl),
        "objective": jax.jit(lambda u: nmpc.objective(cfg, u, x0, u_rl, x_ref)[0]).lower(jnp.zeros((8, 2), jnp.float32)),
    }
    for name, lowered in programs.items():
        dots = [line for line in lowered.as_text().splitlines() if "dot_general" in line]
        assert dots, name
        low = [line.strip()[:160] for line in dots if "precision = [HIGHEST, HIGHEST]" not in line]
        assert not low, f"{name}: {len(low)} of {len(dots)} products below full precision, e.g. {low[0]}"


def test_conjugate_gradient_newton_step():
    """linear_solve="cg": the CG helper converges to the solve (A-norm error non-increasing, as CG's is), and a
    fast receding-horizon run with it keeps the constraints exact and ends near the Cholesky run's costs."""
    rng = np.random.default_rng(7)
    q, _ = np.linalg.qr(rng.normal(size=(40, 40)))
    a = q @ np.diag(np.linspace(1.0, 20.0, 40)) @ q.T  # condition number 20
    b = rng.normal(size=40)
    exact = np.linalg.solve(a, b)
    errs = []
    for k in (1, 2, 4, 8, 16, 40):
        e = np.asarray(nmpc._conjugate_gradients(jnp.asarray(a), jnp.asarray(b), k)) - exact
        errs.append(float(e @ a @ e))
    assert all(e1 <= e0 * (1 + 1e-9) for e0, e1 in zip(errs, errs[1:]))
    assert errs[-1] <= 1e-12 * errs[0] and errs[2] < 0.5 * errs[0]
    with pytest.raises(ValueError, match="linear_solve"):
        nmpc.NMPCConfig.fast(linear_solve="qr")
    n = 8
    paths = _arc_paths(np.random.default_rng(5), n)
    x_start = jnp.asarray(_on_path_states(np.random.default_rng(6), paths))
    u_rl = jnp.asarray(np.random.default_rng(8).uniform([-45.0, -4.0], [45.0, 4.0], (n, 2)))
    costs = {}
    for solver in ("cholesky", "cg"):
        cfg = nmpc.NMPCConfig.fast(linear_solve=solver)
        x, warm, total = x_start, _cold(cfg, n), 0.0
        for _ in range(4):
            sol, _ = _solve(cfg, x, u_rl, jnp.asarray(paths), warm=warm)
            u = np.asarray(sol.u)
            assert np.all(u >= cfg.u_min - 1e-9) and np.all(u <= cfg.u_max + 1e-9)
            assert (np.abs(u[..., 1]) - cfg.kappa_max_rad_mm * (np.abs(u[..., 0]) + cfg.eps_mm_s)).max() <= 1e-9
            assert float(np.max(sol.d_violation_mm)) <= cfg.d_max_mm * 1e-3
            total = total + np.asarray(sol.cost)
            x = K.step(x, sol.u[:, 0], cfg.dt_s, cfg.smoothing)
            warm = jax.vmap(nmpc.shift)(sol)
        costs[solver] = total
    ratio = costs["cg"] / costs["cholesky"]
    print("cg / cholesky summed costs per instance:", np.round(ratio, 4))
    assert np.median(ratio) <= 1.05 and ratio.max() <= 1.5
