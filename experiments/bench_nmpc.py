"""NMPC refinement: our batched projected-gradient solver against CasADi + IPOPT.

Builds random instances (curved centrelines, tips near them, intents that are fine, that break
the curvature limit, or that would leave the tube around the centreline), solves the *same*
discretised problem with CasADi nlpsol / IPOPT (multiple shooting, tol 1e-6, exact Hessian) and
with :func:`endojax.control.nmpc.solve`, and reports the cost gap, constraint violations and
time per solve. Both costs are evaluated by the same float64 objective.

    python experiments/bench_nmpc.py --out benchmarks/                 # CPU, with IPOPT
    python experiments/bench_nmpc.py --no-ipopt --out benchmarks/      # GPU machine (no casadi)

Writes ``benchmarks/nmpc_<device>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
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


def make_instances(seed: int, n: int, config: nmpc.NMPCConfig, m: int = 32):
    """Random problems as float64 numpy arrays.

    Returns dict with x0 (n, 5), u_rl (n, 2), x_ref (n, H+1, 5), path (n, m, 2), lam (n,), kind (n,).
    """
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("x0", "u_rl", "path", "lam", "kind")}
    for i in range(n):
        path = random_path(rng, m)
        length = np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))
        s0 = rng.uniform(0.0, 0.3) * length
        p, t = (np.asarray(a) for a in kinematic.point_at_arclength(jnp.asarray(path), jnp.asarray(s0)))
        normal = np.array([-t[1], t[0]])
        pos = p + rng.uniform(-1.2, 1.2) * normal
        th = np.arctan2(t[1], t[0]) + rng.uniform(-0.5, 0.5)
        speed = rng.uniform(0.0, 20.0)
        dv = th + rng.uniform(-0.15, 0.15)
        x0 = np.array([pos[0], pos[1], speed * np.cos(dv), speed * np.sin(dv), th])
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


# ----------------------------------------------------------------------------- evaluation


def evaluate(config, inst, u):
    """float64 cost and violations of controls u (n, H, 2) on the instances."""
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


def projected_intent(config, inst):
    """(n, H, 2) the intent projected onto the control set in the R-norm, repeated (initial guess)."""
    c = config
    with jax.enable_x64(True):
        u = project(jnp.asarray(inst["u_rl"]), c.u_min, c.u_max, c.kappa_max_rad_mm, c.eps_mm_s,
                    jnp.asarray([c.r_v_s2_per_mm2, c.r_omega_s2_per_rad2]))
    return np.repeat(np.asarray(u)[:, None, :], c.horizon, axis=1)


def ours_solver(config, dtype=jnp.float32, chunk=None):
    """jit(vmap(solve)) over instances with per-instance weights; ``chunk``: lax.map over vmapped
    chunks of that many instances (cache-friendlier on CPU)."""

    def one(x0, url, xref, path, w):
        return nmpc.solve(config, x0, url, xref, path, None, w)

    if not chunk:
        return jax.jit(jax.vmap(one))
    return jax.jit(lambda *a: jax.lax.map(lambda t: one(*t), a, batch_size=int(chunk)))


def run_ours(config, inst, dtype=jnp.float32):
    f = ours_solver(config, dtype)
    args = [jnp.asarray(inst[k], dtype) for k in ("x0", "u_rl", "x_ref", "path")]
    sol = f(*args, weights_for(config, inst["lam"], dtype))
    return jax.tree.map(np.asarray, sol)


def time_call(f, args, repeats: int) -> float:
    """Median seconds per call (after one warm-up / compile call)."""
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def time_batches(config, batches, m, dtype=jnp.float32, chunk=None):
    """ms per receding-horizon step (one batched solve) for each batch size."""
    rows = []
    for b in batches:
        use_chunk = chunk if chunk and b > chunk else None
        inst = make_instances(1234, min(b, 256), config, m)
        idx = np.arange(b) % inst["x0"].shape[0]
        sel = {k: v[idx] for k, v in inst.items()}
        args = [jnp.asarray(sel[k], dtype) for k in ("x0", "u_rl", "x_ref", "path")]
        w = weights_for(config, sel["lam"], dtype)
        f = ours_solver(config, dtype, use_chunk)
        repeats = 30 if b <= 64 else (5 if b <= 1024 else 3)
        sec = time_call(lambda *a: f(*a, w), args, repeats)
        rows.append({"batch": int(b), "ms_per_step": 1e3 * sec, "us_per_solve": 1e6 * sec / b,
                     "chunk": int(use_chunk) if use_chunk else None})
        print(f"  batch {b:5d}: {1e3 * sec:9.3f} ms per step, {1e6 * sec / b:8.2f} us per solve"
              + (f" (chunks of {use_chunk})" if use_chunk else ""), flush=True)
    return rows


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
    s = name.split(":", 1)[0] if name.startswith("cpu") else name.split(":", 1)[1]
    return re.sub(r"[^a-z0-9]+", "_", s.lower()).strip("_")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--instances", type=int, default=200)
    ap.add_argument("--batches", type=str, default="1,64,1024,4096")
    ap.add_argument("--points", type=int, default=32, help="centreline polyline points M")
    ap.add_argument("--no-ipopt", action="store_true", help="skip the CasADi/IPOPT comparison")
    ap.add_argument("--outer", type=int, default=None, help="override NMPCConfig.outer_iterations")
    ap.add_argument("--inner", type=int, default=None, help="override NMPCConfig.inner_iterations")
    ap.add_argument("--unroll", type=int, default=None, help="override NMPCConfig.scan_unroll")
    ap.add_argument("--chunk", type=int, default=0,
                    help="time batches larger than this as lax.map over vmapped chunks (CPU cache); 0 = one vmap")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=str, default="benchmarks/")
    args = ap.parse_args(argv)

    over = {"horizon": args.horizon}
    if args.outer is not None:
        over["outer_iterations"] = args.outer
    if args.inner is not None:
        over["inner_iterations"] = args.inner
    if args.unroll is not None:
        over["scan_unroll"] = args.unroll
    config = nmpc.default_config(**over)
    dev = device_name()
    print(f"device: {dev}  horizon {config.horizon}  iterations {config.outer_iterations}x{config.inner_iterations}")

    inst = make_instances(args.seed, args.instances, config, args.points)
    sol = run_ours(config, inst)
    j_ours, box_o, curv_o, dc_o = evaluate(config, inst, sol.u)
    result = {
        "device": dev,
        "command": "python experiments/bench_nmpc.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "load_average_at_start": list(os.getloadavg()),
        "jax": jax.__version__,
        "dtype": "float32",
        "horizon": config.horizon,
        "instances": int(args.instances),
        "path_points": int(args.points),
        "iterations": {"outer": config.outer_iterations, "inner": config.inner_iterations},
        "config": {k: v for k, v in vars(config).items()},
        "max_violation": {
            "box": float(box_o.max()),
            "curvature_rad_s": float(curv_o.max()),
            "d_c_mm": float(dc_o.max()),
            "d_c_limit_mm": 1e-3 * config.d_max_mm,
        },
    }

    if not args.no_ipopt:
        ref = IpoptReference(config, args.points)
        u0 = projected_intent(config, inst)
        u_ip, status, secs = [], [], []
        for i in range(args.instances):
            u, st, s = ref.solve(inst["x0"][i], inst["u_rl"][i], inst["x_ref"][i], inst["path"][i], inst["lam"][i], u0[i])
            u_ip.append(u)
            status.append(st)
            secs.append(s)
        u_ip = np.asarray(u_ip)
        ok = np.array([s in ("Solve_Succeeded", "Solved_To_Acceptable_Level") for s in status])
        j_ip, box_i, curv_i, dc_i = evaluate(config, inst, u_ip)
        gap = cost_gap(j_ours, j_ip)
        g = gap[ok]
        print(f"IPOPT solved {ok.sum()}/{len(ok)}; median {1e3 * np.median(secs):.2f} ms per solve")
        print(f"cost gap (ours - ipopt)/ipopt: median {np.median(g):.2e}, p95 {np.percentile(g, 95):.2e}, max {g.max():.2e}")
        per_kind = {}
        for k, name in enumerate(("ordinary", "curvature", "leaving_tube")):
            sel = ok & (inst["kind"] == k)
            per_kind[name] = {"n": int(sel.sum()), "median_cost_gap": float(np.median(gap[sel])),
                              "p95_cost_gap": float(np.percentile(gap[sel], 95))}
        per_lam = {}
        for lam in np.unique(inst["lam"]):
            sel = ok & (inst["lam"] == lam)
            per_lam[f"{lam:g}"] = {"n": int(sel.sum()), "median_cost_gap": float(np.median(gap[sel])),
                                   "p95_cost_gap": float(np.percentile(gap[sel], 95)),
                                   "dc_violated": int(np.sum(dc_o[sel] > 1e-3 * config.d_max_mm))}
        tol = 1e-3 * config.d_max_mm
        active_dc = float(np.mean(np.asarray(sol.multipliers).max(axis=1)[ok] > 0))
        result.update(
            {
                "ipopt_solved": int(ok.sum()),
                "ipopt_status_counts": {s: status.count(s) for s in sorted(set(status))},
                "median_cost_gap": float(np.median(g)),
                "p95_cost_gap": float(np.percentile(g, 95)),
                "p90_cost_gap": float(np.percentile(g, 90)),
                "max_cost_gap": float(g.max()),
                "min_cost_gap": float(g.min()),
                "fraction_gap_within_1pct": float(np.mean(g <= 1e-2)),
                "fraction_gap_within_5pct": float(np.mean(g <= 5e-2)),
                "gap_floor": GAP_FLOOR,
                "cost_gap_by_kind": per_kind,
                "cost_gap_by_lambda": per_lam,
                # Over the instances IPOPT solves (feasible ones); "all" includes IPOPT-infeasible ones.
                "max_violation": {
                    "box": float(box_o[ok].max()),
                    "curvature_rad_s": float(curv_o[ok].max()),
                    "d_c_mm": float(dc_o[ok].max()),
                    "d_c_limit_mm": tol,
                    "d_c_violated_instances": int(np.sum(dc_o[ok] > tol)),
                },
                "max_violation_all_instances": {
                    "box": float(box_o.max()), "curvature_rad_s": float(curv_o.max()), "d_c_mm": float(dc_o.max())},
                "fraction_dc_active": active_dc,
                "fraction_curvature_active": float(np.mean(
                    np.abs(np.abs(u_ip[:, :, 1]) - config.kappa_max_rad_mm * (np.abs(u_ip[:, :, 0]) + config.eps_mm_s)).min(1)[ok] < 1e-4)),
                "ipopt_ms_per_solve": 1e3 * float(np.median(secs)),
                "ipopt_ms_p95": 1e3 * float(np.percentile(secs, 95)),
                "ipopt_max_violation": {"box": float(box_i[ok].max()), "curvature_rad_s": float(curv_i[ok].max()),
                                        "d_c_mm": float(dc_i[ok].max())},
            }
        )
    print("timing ours:")
    batches = [int(b) for b in args.batches.split(",") if b]
    rows = time_batches(config, batches, args.points, chunk=args.chunk or None)
    result["batches"] = rows
    result["load_average_at_end"] = list(os.getloadavg())
    single = [r for r in rows if r["batch"] == 1]
    if single:
        result["ours_single_ms"] = single[0]["ms_per_step"]

    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"nmpc_{slug(dev)}" + ("" if config.horizon == 20 else f"_h{config.horizon}"))
    with open(stem + ".json", "w") as fh:
        json.dump(result, fh, indent=2, default=float)
    with open(stem + ".md", "w") as fh:
        fh.write(markdown(result))
    print(f"wrote {stem}.json and {stem}.md")
    return result


def markdown(r) -> str:
    lines = [
        f"# NMPC refinement benchmark: {r['device']}",
        "",
        f"jax {r['jax']}, {r['dtype']}, horizon H = {r['horizon']}, {r['instances']} random instances, "
        f"centreline M = {r['path_points']} points, {r['iterations']['outer']} AL rounds x "
        f"{r['iterations']['inner']} FISTA iterations. Generated by `experiments/bench_nmpc.py`.",
        "",
    ]
    if "median_cost_gap" in r:
        mv, iv = r["max_violation"], r["ipopt_max_violation"]
        lines += [
            "| quantity | ours | CasADi + IPOPT (tol 1e-6) | target |",
            "|---|---|---|---|",
            f"| median cost gap (J_ours - J_ipopt) / J_ipopt | {r['median_cost_gap']:.2e} | 0 | <= 1e-2 |",
            f"| p95 cost gap | {r['p95_cost_gap']:.2e} | 0 | <= 5e-2 |",
            f"| max box violation | {mv['box']:.1e} | {iv['box']:.1e} | <= 1e-6 |",
            f"| max curvature violation (rad/s) | {mv['curvature_rad_s']:.1e} | {iv['curvature_rad_s']:.1e} | <= 1e-6 |",
            f"| max d_C violation (mm) | {mv['d_c_mm']:.1e} ({mv['d_c_violated_instances']} instances > limit) | "
            f"{iv['d_c_mm']:.1e} | <= {mv['d_c_limit_mm']:.0e} |",
            f"| ms per solve (single) | {r.get('ours_single_ms', float('nan')):.3f} | {r['ipopt_ms_per_solve']:.2f} (median) | < 0.5, >= 10x faster |",
            "",
            f"IPOPT solved {r['ipopt_solved']} / {r['instances']} ({r['ipopt_status_counts']}); gaps and violations are over "
            f"those (relative gap with J_ipopt floored at {r['gap_floor']:g}). Gap within 1%: "
            f"{100 * r['fraction_gap_within_1pct']:.0f}% of instances, within 5%: {100 * r['fraction_gap_within_5pct']:.0f}%. "
            f"d_C active at our solution: {100 * r['fraction_dc_active']:.0f}%; curvature active at IPOPT's: "
            f"{100 * r['fraction_curvature_active']:.0f}%.",
            "",
            "| lambda_MPC | n | median gap | p95 gap | d_C violated |",
            "|---|---|---|---|---|",
        ]
        for lam, row in r["cost_gap_by_lambda"].items():
            lines.append(f"| {lam} | {row['n']} | {row['median_cost_gap']:.2e} | {row['p95_cost_gap']:.2e} | {row['dc_violated']} |")
        lines += [
            "",
        ]
    else:
        mv = r["max_violation"]
        lines += [
            f"Max violations (ours): box {mv['box']:.1e}, curvature {mv['curvature_rad_s']:.1e} rad/s, "
            f"d_C {mv['d_c_mm']:.1e} mm (limit {mv['d_c_limit_mm']:.0e}). IPOPT comparison not run here.",
            "",
        ]
    if "load_average_at_start" in r:
        lines += [f"1-minute load average at start / end: {r['load_average_at_start'][0]:.1f} / "
                  f"{r['load_average_at_end'][0]:.1f} (a shared machine inflates the times).", ""]
    lines += ["| batch | ms per receding-horizon step | us per solve | how |", "|---|---|---|---|"]
    for row in r["batches"]:
        how = f"lax.map over vmapped chunks of {row['chunk']}" if row.get("chunk") else "one vmap"
        lines.append(f"| {row['batch']} | {row['ms_per_step']:.3f} | {row['us_per_solve']:.2f} | {how} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
