"""NMPC refinement: our batched projected Gauss-Newton solver against CasADi + IPOPT.

Builds random feasible instances (curved centrelines, tips inside the tube, intents that are fine,
that break the curvature limit, or that would leave the tube), solves the *same* discretised
problem with CasADi nlpsol / IPOPT (multiple shooting, tol 1e-6, exact Hessian) and with
:func:`endojax.control.nmpc.solve`, and reports, for each named configuration (``--configs``,
default ``accurate,fast``; see ``nmpc.named_config``):

* cold quality: cost gap to IPOPT and constraint violations on the instances (one cold solve each);
* warm-started receding-horizon sequences (``--sequences`` x ``--steps``): the first solve of each
  by the accurate configuration (an episode start), the rest by this configuration warm-started
  from the shifted previous solution, the kinematic model as the plant and a drifting intent; every
  solve compared with IPOPT on the same problem (needs casadi);
* time of one receding-horizon step (reference + warm-started solve + shift, one jitted batch) per
  ``--batches`` size; batch 1 is the single-solve latency (median and min).

The problem is non-convex (heading, the two-sided control set, the tube) and IPOPT's answer depends
on its initial guess, so the reference is the best feasible IPOPT solution over three kinds of
initial guess (the projected intent repeated, u = 0, the centreline-following controls).

CPU (with casadi; also writes the per-instance reference costs nmpc_ipopt_reference.json):

    python experiments/bench_nmpc.py --out benchmarks/

GPU machine (no casadi: cold gaps against the CPU's reference file, warm sequences without an
IPOPT reference; the two configurations and the fast one with its scan unrolled, batch 4096, one
compile per configuration; add 1 to --batches for the single-solve latency, one more compile each):

    PYTHONUNBUFFERED=1 python experiments/bench_nmpc.py --no-ipopt --reference benchmarks/nmpc_ipopt_reference.json --batches 4096 --configs accurate,fast,fast:scan_unroll=10 --out $OUT/bench

Writes ``nmpc_<device>.json`` and ``.md`` into --out.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import re
import sys
import time

import numpy as np

import jax
import jax.numpy as jnp

from endojax.control import kinematic, nmpc
from endojax.control.projection import project
from endojax.overrides import field_names, parse_overrides as parse_key_values

# ----------------------------------------------------------------------------- instances


def random_path(rng: np.random.Generator, m: int) -> np.ndarray:
    """(m, 2) smooth random centreline in mm (turning radius >= ~12 mm), sometimes padded."""
    ds = rng.uniform(2.5, 4.0)
    n_knots = 4
    knots = rng.uniform(-0.08, 0.08, n_knots)  # path curvature in rad/mm
    curv = np.interp(np.linspace(0, 1, m - 1), np.linspace(0, 1, n_knots), knots)
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(curv[:-1] * ds)])
    steps = ds * np.stack([np.cos(heading), np.sin(heading)], -1)
    path = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)]) + rng.uniform(-50, 50, 2)
    if rng.uniform() < 0.25:  # padded path: a short remaining path to the target
        keep = int(rng.integers(m // 3, m))
        path[keep:] = path[keep - 1]
    return path


def _np_distance(p: np.ndarray, path: np.ndarray) -> np.ndarray:
    """(K,) distance in mm from points p (K, 2) to the polyline path (M, 2) (numpy, float64)."""
    a, e = path[:-1], np.diff(path, axis=0)
    ap = p[:, None, :] - a[None]
    t = np.clip(np.sum(ap * e, -1) / np.maximum(np.sum(e * e, -1), 1e-12), 0.0, 1.0)
    return np.sqrt(np.min(np.sum((ap - t[..., None] * e) ** 2, -1), axis=1))


def _np_point_at_arclength(path: np.ndarray, s: float):
    """Point (2,) and unit tangent (2,) of the polyline at arc length s (numpy, float64)."""
    seg = np.diff(path, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    j = int(np.clip(np.searchsorted(cum, s) - 1, 0, len(seg) - 1))
    while length[j] < 1e-9 and j > 0:  # padded tail: use the last real segment
        j -= 1
    t = np.clip((s - cum[j]) / max(length[j], 1e-9), 0.0, 1.0)
    return path[j] + t * seg[j], seg[j] / max(length[j], 1e-9)


def braking_positions(x0: np.ndarray, config: nmpc.NMPCConfig) -> np.ndarray:
    """(H + 1, 2) tip positions under u = 0 (the tip brakes: v decays by (1 - a) per step)."""
    p, v = x0[:2].copy(), x0[2:4].copy()
    out = [p.copy()]
    for _ in range(config.horizon):
        p = p + v * config.dt_s
        v = (1.0 - config.smoothing) * v
        out.append(p.copy())
    return np.asarray(out)


def make_instances(seed: int, n: int, config: nmpc.NMPCConfig, m: int = 32, margin: float = 0.9):
    """Random problems as float64 numpy arrays, each with a known feasible point.

    The tip starts within 1.2 mm of a curved centreline, heading up to 0.5 rad off it, at up to
    20 mm/s. States are redrawn until braking (u = 0, which is admissible) keeps d_C <= margin *
    d_max at x_2 .. x_H, so every instance is feasible. A third of the intents are ordinary, a third
    slow and turning hard (curvature binds), a third fast and turning away (they would leave the
    tube: d_C binds; some lie outside the box). lambda is drawn from {0, 0.1, 0.1, 0.3, 0.5, 0.9}.
    Pure numpy up to x_ref (float64), so every device builds the same instances.

    Returns dict with x0 (n, 5), u_rl (n, 2), x_ref (n, H+1, 5), path (n, m, 2), lam (n,), kind (n,),
    redraws (n,) (rejected start states per instance).
    """
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("x0", "u_rl", "path", "lam", "kind", "redraws")}
    for i in range(n):
        path = random_path(rng, m)
        length = np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))
        for tries in range(1000):
            p, t = _np_point_at_arclength(path, rng.uniform(0.0, 0.3) * length)
            pos = p + rng.uniform(-1.2, 1.2) * np.array([-t[1], t[0]])
            th = np.arctan2(t[1], t[0]) + rng.uniform(-0.5, 0.5)
            speed = rng.uniform(0.0, 20.0)
            dv = th + rng.uniform(-0.15, 0.15)
            x0 = np.array([pos[0], pos[1], speed * np.cos(dv), speed * np.sin(dv), th])
            if np.all(_np_distance(braking_positions(x0, config)[2:], path) <= margin * config.d_max_mm):
                break
        kind = i % 3
        if kind == 0:  # ordinary intent
            u = np.array([rng.uniform(0.0, 35.0), rng.uniform(-1.0, 1.0)])
        elif kind == 1:  # slow and turning hard: the curvature limit binds
            u = np.array([rng.uniform(-6.0, 6.0), rng.uniform(-3.5, 3.5)])
        else:  # fast and turning away: would leave the tube, d_C binds (sometimes outside the box)
            u = np.array([rng.uniform(15.0, 40.0), rng.choice([-1, 1]) * rng.uniform(1.0, 3.5)])
        out["x0"].append(x0)
        out["u_rl"].append(u)
        out["path"].append(path)
        out["lam"].append(rng.choice([0.0, 0.1, 0.1, 0.3, 0.5, 0.9]))
        out["kind"].append(kind)
        out["redraws"].append(tries)
    inst = {k: np.asarray(v) for k, v in out.items()}
    ref = jax.vmap(lambda x, pth: kinematic.reference_trajectory(x, pth, config.horizon, config.dt_s, config.v_ref_mm_s))
    with jax.enable_x64(True):
        inst["x_ref"] = np.asarray(ref(jnp.asarray(inst["x0"]), jnp.asarray(inst["path"])))
    return inst


def weights_for(config: nmpc.NMPCConfig, lam: np.ndarray, dtype) -> nmpc.CostWeights:
    """Per-instance CostWeights (leading axis n) that differ only in lambda."""
    base = nmpc.cost_weights(config, dtype)
    n = lam.shape[0]
    return nmpc.CostWeights(
        lambda_mpc=jnp.asarray(lam, dtype),
        q=jnp.broadcast_to(base.q, (n, 5)),
        terminal=jnp.broadcast_to(base.terminal, (n,)),
        r=jnp.broadcast_to(base.r, (n, 2)),
    )


# ----------------------------------------------------------------------------- IPOPT


class IpoptReference:
    """The same NMPC problem in CasADi (multiple shooting), solved by IPOPT (tol 1e-6).

    The NLP is built once with the instance data as parameters, so a solve call times only IPOPT.
    """

    def __init__(self, config: nmpc.NMPCConfig, m: int, tol: float = 1e-6):
        import casadi as ca

        self.config, self.m = config, m
        c, h = config, config.horizon
        X = ca.SX.sym("X", 5, h + 1)
        U = ca.SX.sym("U", 2, h)
        x0 = ca.SX.sym("x0", 5)
        url = ca.SX.sym("url", 2)
        xref = ca.SX.sym("xref", 5, h + 1)
        path = ca.SX.sym("path", 2, m)
        lam = ca.SX.sym("lam")
        q = [c.q_position_per_mm2] * 2 + [c.q_velocity_s2_per_mm2] * 2 + [c.q_heading_per_rad2]
        r = [c.r_v_s2_per_mm2, c.r_omega_s2_per_rad2]
        a, dt = c.smoothing, c.dt_s
        J = 0
        g, lbg, ubg = [X[:, 0] - x0], [0.0] * 5, [0.0] * 5
        for k in range(h):
            xk, uk = X[:, k], U[:, k]
            nxt = ca.vertcat(
                xk[0] + xk[2] * dt,
                xk[1] + xk[3] * dt,
                a * uk[0] * ca.cos(xk[4]) + (1 - a) * xk[2],
                a * uk[0] * ca.sin(xk[4]) + (1 - a) * xk[3],
                xk[4] + uk[1] * dt,
            )
            g.append(X[:, k + 1] - nxt)
            lbg += [0.0] * 5
            ubg += [0.0] * 5
            lim = c.kappa_max_rad_mm * (ca.fabs(uk[0]) + c.eps_mm_s)
            g += [uk[1] - lim, -uk[1] - lim]
            lbg += [-ca.inf] * 2
            ubg += [0.0] * 2
            J += (1 - lam) * (r[0] * (uk[0] - url[0]) ** 2 + r[1] * (uk[1] - url[1]) ** 2)
        for k in range(1, h + 1):
            wk = c.terminal_weight if k == h else 1.0
            J += lam * wk * sum(q[s] * (X[s, k] - xref[s, k]) ** 2 for s in range(5))
        dm2 = c.d_max_mm**2
        for k in range(2, h + 1):
            p = X[0:2, k]
            d2 = None
            for j in range(m - 1):
                pa, pb = path[:, j], path[:, j + 1]
                ab = pb - pa
                ab2 = ca.fmax(ca.dot(ab, ab), 1e-12)
                t = ca.fmin(ca.fmax(ca.dot(p - pa, ab) / ab2, 0.0), 1.0)
                e = p - pa - t * ab
                dj = ca.dot(e, e)
                d2 = dj if d2 is None else ca.fmin(d2, dj)
            g.append((d2 - dm2) / dm2)
            lbg.append(-ca.inf)
            ubg.append(0.0)
        w = ca.vertcat(ca.reshape(X, -1, 1), ca.reshape(U, -1, 1))
        p_all = ca.vertcat(x0, url, ca.reshape(xref, -1, 1), ca.reshape(path, -1, 1), lam)
        nlp = {"x": w, "f": J, "g": ca.vertcat(*g), "p": p_all}
        opts = {"ipopt.tol": tol, "ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": 3000}
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        nx = 5 * (h + 1)
        self.lbw = np.concatenate([-np.inf * np.ones(nx), np.tile(c.u_min, h)])
        self.ubw = np.concatenate([np.inf * np.ones(nx), np.tile(c.u_max, h)])
        self.nx = nx

    def solve(self, x0, u_rl, x_ref, path, lam, u_init):
        """Returns (u (H, 2), status string, seconds)."""
        c, h = self.config, self.config.horizon
        mats = kinematic.rollout_matrices(h, c.dt_s, c.smoothing)
        with jax.enable_x64(True):
            x_init = np.asarray(kinematic.rollout_closed_form(jnp.asarray(x0), jnp.asarray(u_init), mats))
        # casadi reshapes column-major: X[:, k] are consecutive.
        w0 = np.concatenate([x_init.reshape(-1), u_init.reshape(-1)])
        p = np.concatenate([x0, u_rl, x_ref.reshape(-1), path.reshape(-1), [lam]])
        t0 = time.perf_counter()
        sol = self.solver(x0=w0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg)
        dt = time.perf_counter() - t0
        status = self.solver.stats()["return_status"]
        u = np.asarray(sol["x"]).reshape(-1)[self.nx :].reshape(h, 2)
        return u, status, dt


def initial_guesses(config, inst):
    """(3, n, H, 2) IPOPT's initial guesses: the projected intent repeated, u = 0, and the
    centreline-following controls projected (the kinds of start our multi-start uses)."""
    c = config
    with jax.enable_x64(True):
        r = jnp.asarray([c.r_v_s2_per_mm2, c.r_omega_s2_per_rad2])
        intent = project(jnp.asarray(inst["u_rl"]), c.u_min, c.u_max, c.kappa_max_rad_mm, c.eps_mm_s, r)
        intent = jnp.broadcast_to(intent[:, None, :], (intent.shape[0], c.horizon, 2))
        follow = jax.vmap(lambda x, xr: nmpc.reference_controls(c, x, xr))(jnp.asarray(inst["x0"]), jnp.asarray(inst["x_ref"]))
        follow = project(follow, c.u_min, c.u_max, c.kappa_max_rad_mm, c.eps_mm_s, r)
        return np.stack([np.asarray(intent), np.zeros(intent.shape), np.asarray(follow)])


IPOPT_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def run_ipopt(config, inst, m):
    """Best feasible IPOPT solution per instance over :func:`initial_guesses`.

    Returns dict: u (n, H, 2) best (NaN where none is feasible), j (n,) its float64 cost (inf where
    none), ok (n,) bool, status (3, n), seconds (3, n), j_all (3, n).
    """
    ref = IpoptReference(config, m)
    guesses = initial_guesses(config, inst)
    n = inst["x0"].shape[0]
    u_all, status, secs = np.zeros(guesses.shape), [], []
    for s in range(guesses.shape[0]):
        st_s, t_s = [], []
        for i in range(n):
            u, st, dt = ref.solve(inst["x0"][i], inst["u_rl"][i], inst["x_ref"][i], inst["path"][i], inst["lam"][i],
                                  guesses[s, i])
            u_all[s, i] = u
            st_s.append(st)
            t_s.append(dt)
        status.append(st_s)
        secs.append(t_s)
    status, secs = np.asarray(status), np.asarray(secs)
    j_all = np.full((guesses.shape[0], n), np.inf)
    for s in range(guesses.shape[0]):
        j, box, curv, dc = evaluate(config, inst, u_all[s])
        good = np.isin(status[s], IPOPT_OK) & (dc <= 1e-3 * config.d_max_mm) & (box <= 1e-6) & (curv <= 1e-6)
        j_all[s] = np.where(good, j, np.inf)
    best = np.argmin(j_all, axis=0)
    ok = np.isfinite(j_all.min(axis=0))
    u_best = np.where(ok[:, None, None], u_all[best, np.arange(n)], np.nan)
    return {"u": u_best, "j": j_all.min(axis=0), "ok": ok, "status": status, "seconds": secs, "j_all": j_all,
            "best_start": best}


# ----------------------------------------------------------------------------- evaluation


def evaluate(config, inst, u):
    """float64 cost and violations (box, curvature rad/s, d_C mm) of controls u (n, H, 2)."""
    c = config
    with jax.enable_x64(True):

        def one(uu, x0, url, xref, path, lam):
            w = nmpc.cost_weights(c, jnp.float64)._replace(lambda_mpc=lam)
            j, x = nmpc.objective(c, uu, x0, url, xref, w)
            d = kinematic.distance_to_polyline(x[2:, :2], path)
            box = jnp.max(jnp.maximum(jnp.maximum(c.u_min - uu, uu - c.u_max), 0.0))
            curv = jnp.max(jnp.maximum(jnp.abs(uu[:, 1]) - c.kappa_max_rad_mm * (jnp.abs(uu[:, 0]) + c.eps_mm_s), 0.0))
            return j, box, curv, jnp.max(jnp.maximum(d - c.d_max_mm, 0.0))

        args = [jnp.asarray(np.asarray(a, np.float64)) for a in (u, inst["x0"], inst["u_rl"], inst["x_ref"], inst["path"], inst["lam"])]
        return [np.asarray(a) for a in jax.jit(jax.vmap(one))(*args)]


# Costs below this (e.g. an intent that is already admissible at lambda = 0, J_ipopt ~ 0) would make
# the relative gap meaningless; 1e-3 is a 1.1 mm/s intent deviation on one step in the R-norm.
GAP_FLOOR = 1e-3


def cost_gap(j_ours, j_ipopt, floor=GAP_FLOOR):
    """(J_ours - J_ipopt) / max(J_ipopt, floor), elementwise."""
    return (np.asarray(j_ours) - np.asarray(j_ipopt)) / np.maximum(np.asarray(j_ipopt), floor)


def single_start_gap(j_start, j_best):
    """Gap of one IPOPT start to the best start; 1e9 where that start failed."""
    return np.where(np.isfinite(j_start), cost_gap(np.where(np.isfinite(j_start), j_start, 0.0), j_best), 1e9)


@functools.lru_cache(maxsize=None)
def step_fn(config, dtype=jnp.float32):
    """jit of one receding-horizon step for a batch: reference trajectory, warm-started solve, shift.

    (x0 (B, 5), u_rl (B, 2), path (B, M, 2), warm (B, ...), weights (B, ...)) -> (Solution, WarmStart).
    """

    def one(x0, url, path, warm, w):
        x_ref = kinematic.reference_trajectory(x0, path, config.horizon, config.dt_s, config.v_ref_mm_s)
        sol = nmpc.solve(config, x0, url, x_ref, path, warm, w)
        return sol, nmpc.shift(sol)

    return jax.jit(jax.vmap(one), compiler_options=nmpc.compiler_options())


def cold_batch(config, b, dtype=jnp.float32):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), nmpc.cold_start(config, dtype))


def tile(inst, b):
    """The instances repeated to b rows (numpy dict)."""
    idx = np.arange(b) % inst["x0"].shape[0]
    return {k: v[idx] for k, v in inst.items()}


def device_args(sel, config, dtype=jnp.float32):
    return ([jnp.asarray(sel[k], dtype) for k in ("x0", "u_rl", "path")], weights_for(config, sel["lam"], dtype))


def time_batch(f, args, budget_s: float = 3.0, max_repeats: int = 30):
    """(compile + first call s, median s per call, repeats, min s per call): repeats fill about ``budget_s``."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    ts = [time.perf_counter() - t0]
    for _ in range(int(min(max_repeats, max(0, budget_s / max(ts[0], 1e-6) - 1)))):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts)), len(ts), float(np.min(ts))


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        model = platform.processor() or "cpu"
        try:
            with open("/proc/cpuinfo") as fh:
                for line in fh:
                    if line.startswith("model name"):
                        model = line.split(":", 1)[1].strip()
                        break
        except OSError:
            pass
        return f"cpu: {model} ({os.cpu_count()} cores)"
    return f"{d.platform}: {d.device_kind}"


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def parse_overrides(items):
    """NMPCConfig overrides from "key=value" strings (values as Python literals; unknown keys fail)."""
    return parse_key_values(items, field_names(nmpc.NMPCConfig), what="NMPCConfig")


def summarise(config, inst, j_ours, box, curv, dc, j_ref, ok):
    """Gap statistics over the instances with a feasible reference (``ok``)."""
    gap = cost_gap(j_ours, j_ref)
    g = gap[ok]
    tol = 1e-3 * config.d_max_mm
    out = {
        "compared_instances": int(ok.sum()),
        "median_cost_gap": float(np.median(g)),
        "p95_cost_gap": float(np.percentile(g, 95)),
        "p90_cost_gap": float(np.percentile(g, 90)),
        "max_cost_gap": float(g.max()),
        "min_cost_gap": float(g.min()),
        "fraction_gap_within_1pct": float(np.mean(g <= 1e-2)),
        "fraction_gap_within_5pct": float(np.mean(g <= 5e-2)),
        "fraction_ours_better_by_1pct": float(np.mean(g < -1e-2)),
        "gap_floor": GAP_FLOOR,
        "cost_gap_by_kind": {},
        "cost_gap_by_lambda": {},
    }
    for k, name in enumerate(("ordinary", "curvature", "leaving_tube")):
        sel = ok & (inst["kind"] == k)
        out["cost_gap_by_kind"][name] = {"n": int(sel.sum()), "median_cost_gap": float(np.median(gap[sel])),
                                         "p95_cost_gap": float(np.percentile(gap[sel], 95))}
    for lam in np.unique(inst["lam"]):
        sel = ok & (inst["lam"] == lam)
        out["cost_gap_by_lambda"][f"{lam:g}"] = {
            "n": int(sel.sum()), "median_cost_gap": float(np.median(gap[sel])),
            "p95_cost_gap": float(np.percentile(gap[sel], 95)), "dc_violated": int(np.sum(dc[sel] > tol))}
    return out


def plant_step(config, x, u):
    """float64 numpy kinematic step of states x (n, 5) under controls u (n, 2) (the sequence's plant)."""
    a, dt = config.smoothing, config.dt_s
    px, py, vx, vy, th = x.T
    v, om = u[:, 0], u[:, 1]
    return np.stack([px + vx * dt, py + vy * dt, a * v * np.cos(th) + (1 - a) * vx,
                     a * v * np.sin(th) + (1 - a) * vy, th + om * dt], axis=-1)


def reference_np(config, x0, path):
    """(n, H + 1, 5) float64 reference trajectories (as make_instances computes them)."""
    ref = jax.vmap(lambda x, pth: kinematic.reference_trajectory(x, pth, config.horizon, config.dt_s, config.v_ref_mm_s))
    with jax.enable_x64(True):
        return np.asarray(ref(jnp.asarray(x0, jnp.float64), jnp.asarray(path, jnp.float64)))


def run_sequence(config, f, big, inst, n_seq, steps, seed, f_first=None):
    """Receding-horizon sequences: the first n_seq instances, ``steps`` consecutive solves each.

    Step 0 is a cold solve (by ``f_first`` if given, e.g. the accurate configuration at an episode
    start, else by ``f``); each later one starts from the kinematic plant's state after executing u_0
    (float64), with the intent perturbed by a random walk (sd 2 mm/s and 0.2 rad/s per step, like a
    policy's changing intent) and the solver warm-started from the shifted previous solution. Runs
    through the compiled step ``f`` of batch ``big`` (the sequences tiled), so no extra compile.

    Returns (problems: a dict like make_instances' for all steps x sequences, u (steps * n_seq, H, 2),
    seconds per step (steps,)).
    """
    rng = np.random.default_rng(seed + 1)
    sel = {k: v[:n_seq] for k, v in inst.items()}
    x0, u_rl = sel["x0"].copy(), sel["u_rl"].copy()
    warm = cold_batch(config, big)
    probs, us, secs = [], [], []
    for t in range(steps):
        cur = dict(sel, x0=x0.copy(), u_rl=u_rl.copy(), x_ref=reference_np(config, x0, sel["path"]))
        xs, w = device_args(tile(cur, big), config)
        t0 = time.perf_counter()
        step = f_first if (t == 0 and f_first is not None) else f
        sol, warm = jax.block_until_ready(step(*xs, warm, w))
        secs.append(time.perf_counter() - t0)
        u = np.asarray(sol.u, np.float64)[:n_seq]
        probs.append(cur)
        us.append(u)
        x0 = plant_step(config, x0, u[:, 0])
        u_rl = u_rl + rng.normal(size=u_rl.shape) * np.array([2.0, 0.2])
    problems = {k: np.concatenate([p[k] for p in probs]) for k in probs[0]}
    return problems, np.concatenate(us), np.asarray(secs)


def bench_config(name, config, inst, args, batches, j_ref, ok, have_ipopt):
    """Quality (cold, and along warm-started sequences) and times of one configuration."""
    it = {"homotopy_rounds": config.homotopy_rounds, "homotopy_iterations": config.homotopy_iterations,
          "al_rounds": config.outer_iterations, "iterations_per_round": config.inner_iterations,
          "starts": 1 + len(config.starts),
          "total_iterations_per_start": int(_total_iterations(config))}
    out = {"name": name, "iterations": it, "config": {k: v for k, v in vars(config).items()}}
    print(f"[{name}] {it}", flush=True)
    # Quality: our float32 solutions (cold start) on the instances, evaluated in float64. The solve runs
    # through the same compiled step as the largest timed batch when the instances fit in it.
    big = max(batches + [args.instances])
    f = step_fn(config)
    xs, w = device_args(tile(inst, big), config)
    t0 = time.perf_counter()
    sol, _ = jax.block_until_ready(f(*xs, cold_batch(config, big), w))
    out["compile_and_first_call_s"] = time.perf_counter() - t0
    u_ours = np.asarray(sol.u)[: args.instances]
    j_ours, box_o, curv_o, dc_o = evaluate(config, inst, u_ours)
    tol = 1e-3 * config.d_max_mm
    out["max_violation"] = {"box": float(box_o.max()), "curvature_rad_s": float(curv_o.max()),
                            "d_c_mm": float(dc_o.max()), "d_c_limit_mm": tol,
                            "d_c_violated_instances": int(np.sum(dc_o > tol))}
    out["ours_cost"] = [float(a) for a in j_ours]
    if j_ref is not None:
        out.update(summarise(config, inst, j_ours, box_o, curv_o, dc_o, j_ref, ok))
        print(f"[{name}] cold: cost gap vs IPOPT over {ok.sum()} instances: median {out['median_cost_gap']:.2e}, "
              f"p95 {out['p95_cost_gap']:.2e}, max {out['max_cost_gap']:.2e}", flush=True)
    print(f"[{name}] cold: violations: box {box_o.max():.1e}, curvature {curv_o.max():.1e} rad/s, d_C {dc_o.max():.1e} mm "
          f"({int(np.sum(dc_o > tol))} instances)", flush=True)

    # Warm-started receding-horizon sequences.
    if args.sequences > 0 and args.steps > 0:
        n_seq = min(args.sequences, args.instances, big)
        f_first = step_fn(nmpc.named_config("accurate", **{k: getattr(config, k) for k in PROBLEM_FIELDS}))
        probs, u_seq, secs = run_sequence(config, f, big, inst, n_seq, args.steps, args.seed, f_first)
        j_s, box_s, curv_s, dc_s = evaluate(config, probs, u_seq)
        seq = {"sequences": n_seq, "steps": args.steps, "problems": int(len(j_s)),
               "batch_of_the_compiled_step": big, "ms_per_step_at_that_batch": 1e3 * float(np.median(secs[1:])) if args.steps > 1 else None,
               "max_violation": {"box": float(box_s.max()), "curvature_rad_s": float(curv_s.max()),
                                 "d_c_mm": float(dc_s.max()), "d_c_violated_problems": int(np.sum(dc_s > tol))}}
        if have_ipopt:
            print(f"[{name}] IPOPT on the {len(j_s)} problems of the warm-started sequences ...", flush=True)
            ip = run_ipopt(config, probs, args.points)
            okk = ip["ok"]
            gap = cost_gap(j_s, ip["j"])
            seq.update({"compared_problems": int(okk.sum()),
                        "median_cost_gap": float(np.median(gap[okk])), "p95_cost_gap": float(np.percentile(gap[okk], 95)),
                        "max_cost_gap": float(gap[okk].max()),
                        "fraction_gap_within_5pct": float(np.mean(gap[okk] <= 5e-2)),
                        "warm_steps_only": {"median_cost_gap": float(np.median(gap[n_seq:][okk[n_seq:]])),
                                            "p95_cost_gap": float(np.percentile(gap[n_seq:][okk[n_seq:]], 95))}})
            print(f"[{name}] warm sequences: gap median {seq['median_cost_gap']:.2e}, p95 {seq['p95_cost_gap']:.2e} "
                  f"(warm steps only: p95 {seq['warm_steps_only']['p95_cost_gap']:.2e})", flush=True)
        print(f"[{name}] warm sequences: violations box {box_s.max():.1e}, curvature {curv_s.max():.1e}, d_C "
              f"{dc_s.max():.1e} mm ({int(np.sum(dc_s > tol))} problems)", flush=True)
        out["warm_sequences"] = seq

    print(f"[{name}] timing one receding-horizon step (reference + warm-started solve + shift):", flush=True)
    rows = []
    for b in batches:
        xs, w = device_args(tile(inst, b), config)
        fb = f if b == big else step_fn(config)
        t0 = time.perf_counter()
        sol, warm = jax.block_until_ready(fb(*xs, cold_batch(config, b), w))  # a previous step to warm-start from
        first = time.perf_counter() - t0
        _, sec, n_rep, sec_min = time_batch(fb, (*xs, warm, w), args.time_budget)
        rows.append({"batch": int(b), "ms_per_step": 1e3 * sec, "ms_per_step_min": 1e3 * sec_min,
                     "us_per_solve": 1e6 * sec / b, "compile_and_first_call_s": first, "repeats": n_rep,
                     "load_average": os.getloadavg()[0]})
        if b == 1 and have_ipopt and args.interleaved > 0:
            rows[-1]["interleaved_with_ipopt"] = interleaved_timing(config, fb, (*xs, warm, w), inst, args)
            it_ = rows[-1]["interleaved_with_ipopt"]
            print(f"  interleaved with IPOPT (same load): ours {it_['ours_ms_median']:.3f} ms, IPOPT "
                  f"{it_['ipopt_ms_median']:.2f} ms (from u = 0): IPOPT / ours = {it_['ratio_of_medians']:.1f}", flush=True)
        print(f"  batch {b:5d}: {1e3 * sec:10.3f} ms per step (min {1e3 * sec_min:.3f}), {1e6 * sec / b:9.2f} us per "
              f"solve ({n_rep} repeats; compile + first call {first:.1f} s; load {os.getloadavg()[0]:.1f})", flush=True)
    out["batches"] = rows
    single = [r for r in rows if r["batch"] == 1]
    if single:
        out["ours_single_ms"] = single[0]["ms_per_step"]
        out["ours_single_ms_min"] = single[0]["ms_per_step_min"]
    return out


def interleaved_timing(config, f, args_f, inst, args):
    """Our single solve and one IPOPT solve (from u = 0, of instance i) alternately, ``args.interleaved``
    times each, so that both see the same machine load; medians and their ratio."""
    ref = IpoptReference(config, args.points)
    guesses = initial_guesses(config, inst)
    ours, theirs = [], []
    for r in range(args.interleaved):
        i = r % inst["x0"].shape[0]
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args_f))
        ours.append(time.perf_counter() - t0)
        _, _, dt = ref.solve(inst["x0"][i], inst["u_rl"][i], inst["x_ref"][i], inst["path"][i], inst["lam"][i],
                             guesses[1, i])
        theirs.append(dt)
    return {"pairs": int(args.interleaved), "ours_ms_median": 1e3 * float(np.median(ours)),
            "ipopt_ms_median": 1e3 * float(np.median(theirs)), "ipopt_start": "u = 0",
            "ratio_of_medians": float(np.median(theirs) / np.median(ours)),
            "load_average": os.getloadavg()[0]}


def _total_iterations(config):
    n_h = config.homotopy_rounds
    return (n_h * (config.homotopy_iterations or config.inner_iterations)
            + (config.outer_iterations - n_h) * config.inner_iterations)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--instances", type=int, default=200)
    ap.add_argument("--configs", type=str, default="accurate,fast",
                    help="comma list of named configurations (nmpc.named_config: accurate, fast), each optionally "
                         "with overrides, e.g. fast:scan_unroll=10 or fast:line_search=(1.0,0.5) (commas inside "
                         "parentheses belong to the value)")
    ap.add_argument("--batches", type=str, default="1,64,256", help="batch sizes to time (comma list)")
    ap.add_argument("--points", type=int, default=32, help="centreline polyline points M")
    ap.add_argument("--sequences", type=int, default=40, help="warm-started receding-horizon sequences (0: none)")
    ap.add_argument("--steps", type=int, default=8, help="solves per sequence (the first cold)")
    ap.add_argument("--interleaved", type=int, default=100,
                    help="single-solve timing: this many (ours, IPOPT) pairs alternately, under the same load (0: none)")
    ap.add_argument("--no-ipopt", action="store_true", help="skip CasADi/IPOPT (e.g. on a GPU machine without casadi)")
    ap.add_argument("--reference", type=str, default="",
                    help="with --no-ipopt: per-instance IPOPT costs (nmpc_ipopt_reference.json) for the cost gap")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="NMPCConfig override applied to every configuration (repeatable)")
    ap.add_argument("--time-budget", type=float, default=3.0, help="seconds of repeats per batch size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=str, default="benchmarks/")
    args = ap.parse_args(argv)

    names = [n for n in re.split(r",(?![^()]*\))", args.configs) if n]
    overrides = parse_overrides(args.set)
    configs = {n: config_from_spec(n, horizon=args.horizon, **overrides) for n in names}
    problem = lambda c: {k: v for k, v in vars(c).items() if k in PROBLEM_FIELDS}  # noqa: E731
    base = configs[names[0]]
    if any(problem(c) != problem(base) for c in configs.values()):
        raise SystemExit("--configs: the configurations must pose the same problem (only solver settings may differ)")
    dev = device_name()
    t_start = time.time()
    print(f"device: {dev}  horizon {base.horizon}  configurations {names}", flush=True)
    inst = make_instances(args.seed, args.instances, base, args.points)
    batches = [int(b) for b in args.batches.split(",") if b]
    result = {
        "device": dev,
        "command": "python experiments/bench_nmpc.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "load_average_at_start": list(os.getloadavg()),
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),  # endojax.compilation's defaults included
        "dtype": "float32",
        "horizon": base.horizon,
        "instances": int(args.instances),
        "seed": int(args.seed),
        "path_points": int(args.points),
        "instance_redraws_mean": float(inst["redraws"].mean()),
    }

    j_ref = ok = None
    if not args.no_ipopt:
        print("IPOPT from 3 initial guesses per instance ...", flush=True)
        ip = run_ipopt(base, inst, args.points)
        j_ref, ok = ip["j"], ip["ok"]
        j_int, box_i, curv_i, dc_i = evaluate(base, inst, np.where(ok[:, None, None], ip["u"], 0.0))
        statuses = ip["status"].reshape(-1).tolist()
        result.update({
            "ipopt_status_counts": {s: statuses.count(s) for s in sorted(set(statuses))},
            "ipopt_feasible_instances": int(ok.sum()),
            "ipopt_best_start_counts": {name: int(np.sum(ip["best_start"][ok] == s))
                                        for s, name in enumerate(("intent", "zero", "centreline"))},
            "ipopt_ms_per_solve": 1e3 * float(np.median(ip["seconds"])),
            "ipopt_ms_per_solve_from_intent": 1e3 * float(np.median(ip["seconds"][0])),
            "ipopt_ms_p95": 1e3 * float(np.percentile(ip["seconds"], 95)),
            "ipopt_ms_three_starts_median": 1e3 * float(np.median(ip["seconds"].sum(0))),
            "ipopt_load_average_after": os.getloadavg()[0],
            "ipopt_max_violation": {"box": float(box_i[ok].max()), "curvature_rad_s": float(curv_i[ok].max()),
                                    "d_c_mm": float(dc_i[ok].max())},
            # A failed start counts as a gap of 1e9 (so it sits in the upper percentiles).
            "ipopt_single_start_cost_gap_vs_best": {
                name: {"median": float(np.median(single_start_gap(ip["j_all"][s][ok], j_ref[ok]))),
                       "p95": float(np.percentile(single_start_gap(ip["j_all"][s][ok], j_ref[ok]), 95)),
                       "failed": int(np.sum(~np.isfinite(ip["j_all"][s][ok])))}
                for s, name in enumerate(("intent", "zero", "centreline"))},
        })
        os.makedirs(args.out, exist_ok=True)
        ref_path = os.path.join(args.out, "nmpc_ipopt_reference.json")
        with open(ref_path, "w") as fh:
            json.dump({"seed": args.seed, "instances": args.instances, "horizon": base.horizon,
                       "path_points": args.points, "j_ipopt": [float(a) if np.isfinite(a) else None for a in j_ref]},
                      fh, indent=0)
        print(f"wrote {ref_path}; IPOPT median {result['ipopt_ms_per_solve']:.1f} ms per solve", flush=True)
    elif args.reference:
        with open(args.reference) as fh:
            ref = json.load(fh)
        same = (ref["seed"], ref["instances"], ref["horizon"], ref["path_points"]) == (
            args.seed, args.instances, base.horizon, args.points)
        if not same:
            raise SystemExit(f"--reference {args.reference} was made for other instances: {ref}")
        j_ref = np.array([np.inf if a is None else a for a in ref["j_ipopt"]])
        ok = np.isfinite(j_ref)
        result["reference_file"] = args.reference

    result["configs"] = {}
    for n in names:
        result["configs"][n] = bench_config(n, configs[n], inst, args, batches, j_ref, ok, not args.no_ipopt)
    result["load_average_at_end"] = list(os.getloadavg())
    result["wall_s"] = time.time() - t_start

    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"nmpc_{slug(dev)}" + ("" if base.horizon == 20 else f"_h{base.horizon}"))
    with open(stem + ".json", "w") as fh:
        json.dump(result, fh, indent=1, default=float)
    with open(stem + ".md", "w") as fh:
        fh.write(markdown(result))
    print(f"wrote {stem}.json and {stem}.md ({result['wall_s']:.0f} s)")
    return result


def config_from_spec(spec: str, **overrides) -> nmpc.NMPCConfig:
    """A configuration from ``name`` or ``name:key=value:key=value`` (nmpc.named_config + overrides)."""
    name, *items = spec.split(":")
    return nmpc.named_config(name, **{**overrides, **parse_overrides(items)})


# The fields that define the optimisation problem (the rest are solver settings).
PROBLEM_FIELDS = ("horizon", "dt_s", "smoothing", "v_min_mm_s", "v_max_mm_s", "omega_min_rad_s", "omega_max_rad_s",
                  "kappa_max_rad_mm", "eps_mm_s", "d_max_mm", "v_ref_mm_s", "lambda_mpc", "q_position_per_mm2",
                  "q_velocity_s2_per_mm2", "q_heading_per_rad2", "terminal_weight", "r_v_s2_per_mm2",
                  "r_omega_s2_per_rad2")


def markdown(r) -> str:
    names = list(r["configs"])
    lines = [
        f"# NMPC refinement benchmark: {r['device']}",
        "",
        f"jax {r['jax']} (XLA_FLAGS `{r.get('xla_flags', '')}`), {r['dtype']}, horizon H = {r['horizon']}, {r['instances']} random feasible instances "
        f"(seed {r['seed']}), centreline M = {r['path_points']} points. Command: `{r['command']}`. "
        f"1-minute load average at start / end: {r['load_average_at_start'][0]:.1f} / {r['load_average_at_end'][0]:.1f} "
        f"(other jobs on a shared machine inflate the times); whole run {r['wall_s']:.0f} s.",
        "",
        "Configurations (`nmpc.named_config`): " + "; ".join(
            f"**{n}**: {c['iterations']['starts']} start(s) x {c['iterations']['total_iterations_per_start']} "
            f"projected Gauss-Newton iterations ({c['iterations']['al_rounds']} AL rounds, "
            f"{c['iterations']['homotopy_rounds']} of them homotopy)" for n, c in r["configs"].items()) + ".",
        "",
    ]
    has_gap = "median_cost_gap" in r["configs"][names[0]]
    ipms = f"{r['ipopt_ms_per_solve']:.1f} ms" if "ipopt_ms_per_solve" in r else "-"
    head = "| quantity | " + " | ".join(names) + " | target |"
    lines += [head, "|---" * (len(names) + 2) + "|"]
    C = [r["configs"][n] for n in names]

    def row(label, fn, target):
        lines.append(f"| {label} | " + " | ".join(fn(c) for c in C) + f" | {target} |")

    if has_gap:
        row("cold: median cost gap vs IPOPT", lambda c: f"{c['median_cost_gap']:.2e}", "<= 1e-2")
        row("cold: p95 cost gap", lambda c: f"{c['p95_cost_gap']:.2e} ({100 * c['fraction_gap_within_5pct']:.1f}% within 5%)",
            "<= 5e-2")
    row("cold: max box / curvature violation", lambda c: f"{c['max_violation']['box']:.1e} / "
        f"{c['max_violation']['curvature_rad_s']:.1e}", "<= 1e-6")
    row("cold: max d_C violation (mm)", lambda c: f"{c['max_violation']['d_c_mm']:.1e} "
        f"({c['max_violation']['d_c_violated_instances']} > limit)", f"<= {C[0]['max_violation']['d_c_limit_mm']:.0e}")
    if all("warm_sequences" in c for c in C):
        s0 = C[0]["warm_sequences"]
        if "median_cost_gap" in s0:
            row(f"warm sequences ({s0['sequences']} x {s0['steps']} solves): median / p95 gap",
                lambda c: f"{c['warm_sequences']['median_cost_gap']:.2e} / {c['warm_sequences']['p95_cost_gap']:.2e}",
                "<= 1e-2 / 5e-2")
            row("warm steps only (1..): p95 gap", lambda c: f"{c['warm_sequences']['warm_steps_only']['p95_cost_gap']:.2e}",
                "<= 5e-2")
        row("warm sequences: max box / curvature / d_C (mm)", lambda c: "{:.1e} / {:.1e} / {:.1e} ({} > limit)".format(
            c["warm_sequences"]["max_violation"]["box"], c["warm_sequences"]["max_violation"]["curvature_rad_s"],
            c["warm_sequences"]["max_violation"]["d_c_mm"], c["warm_sequences"]["max_violation"]["d_c_violated_problems"]),
            "")
    if all("ours_single_ms" in c for c in C):
        row("single solve (ms, median / min)", lambda c: f"{c['ours_single_ms']:.3f} / {c['ours_single_ms_min']:.3f}",
            f"< 0.5 (IPOPT {ipms} median of the reference solves)")
    if all("interleaved_with_ipopt" in c["batches"][0] for c in C if c["batches"] and c["batches"][0]["batch"] == 1) \
            and all(c["batches"] and c["batches"][0]["batch"] == 1 for c in C):
        row("single solve interleaved with IPOPT (u = 0 start): ours / IPOPT ms, IPOPT / ours",
            lambda c: "{:.3f} / {:.2f}, {:.1f}x".format(c["batches"][0]["interleaved_with_ipopt"]["ours_ms_median"],
                                                        c["batches"][0]["interleaved_with_ipopt"]["ipopt_ms_median"],
                                                        c["batches"][0]["interleaved_with_ipopt"]["ratio_of_medians"]),
            ">= 10x")
    for b in [row_["batch"] for row_ in C[0]["batches"] if row_["batch"] != 1]:
        def cell(c, b=b):
            x = [q for q in c["batches"] if q["batch"] == b]
            return f"{x[0]['ms_per_step']:.3f} ms ({x[0]['us_per_solve']:.2f} us/solve)" if x else "-"
        row(f"batch {b}: one receding-horizon step", cell, "<= 1 ms at 4096 (GPU)")
    lines.append("")
    lines.append("A receding-horizon step: the reference trajectory, one warm-started solve per environment and the "
                 "shift, as one jitted batch (fixed work: warm starts change the answer, not the time). Times are "
                 "medians of repeats (min alongside for the single solve); the load average during each timing is in "
                 "the JSON.")
    lines.append("")
    if "ipopt_status_counts" in r:
        lines += [
            f"IPOPT reference: the best feasible of 3 IPOPT solves per instance (from the projected intent, "
            f"u = 0, the centreline-following controls); statuses {r['ipopt_status_counts']}; best start "
            f"{r['ipopt_best_start_counts']}. A single IPOPT start against that best: "
            + ", ".join(f"{k} median {v['median']:.1e} / p95 {v['p95']:.2f} ({v['failed']} failed)"
                        for k, v in r["ipopt_single_start_cost_gap_vs_best"].items())
            + f". IPOPT time per solve: median {r['ipopt_ms_per_solve']:.1f} ms (from the intent "
            f"{r['ipopt_ms_per_solve_from_intent']:.1f} ms), p95 {r['ipopt_ms_p95']:.1f} ms, three starts "
            f"{r['ipopt_ms_three_starts_median']:.1f} ms.",
            "",
        ]
    elif "reference_file" in r:
        lines += [f"IPOPT costs from `{r['reference_file']}` (same instances, made on the CPU); the warm "
                  "sequences have no IPOPT reference here (their states depend on this run's solutions).", ""]
    if has_gap:
        for n, c in zip(names, C):
            lines += [f"**{n}**, cold, by lambda_MPC and by intent kind:", "",
                      "| lambda_MPC | n | median gap | p95 gap | d_C violated |", "|---|---|---|---|---|"]
            for lam, rw in c["cost_gap_by_lambda"].items():
                lines.append(f"| {lam} | {rw['n']} | {rw['median_cost_gap']:.2e} | {rw['p95_cost_gap']:.2e} | {rw['dc_violated']} |")
            lines += ["", "| intent kind | n | median gap | p95 gap |", "|---|---|---|---|"]
            for kind, rw in c["cost_gap_by_kind"].items():
                lines.append(f"| {kind} | {rw['n']} | {rw['median_cost_gap']:.2e} | {rw['p95_cost_gap']:.2e} |")
            lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
