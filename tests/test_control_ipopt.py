"""A small version of experiments/bench_nmpc.py: our NMPC against CasADi + IPOPT on the same problem."""

import importlib.util
import pathlib

import numpy as np
import pytest

pytest.importorskip("casadi")

import jax.numpy as jnp  # noqa: E402

from endojax.control import nmpc  # noqa: E402

_BENCH = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "bench_nmpc.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_nmpc", _BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_matches_ipopt_on_twenty_instances(bench):
    config = nmpc.default_config()
    n, m = 20, 32
    inst = bench.make_instances(7, n, config, m)
    sol = bench.run_ours(config, inst, jnp.float32)
    j_ours, box, curv, dc = bench.evaluate(config, inst, np.asarray(sol.u))
    ref = bench.IpoptReference(config, m)
    u0 = bench.projected_intent(config, inst)
    out = [ref.solve(inst["x0"][i], inst["u_rl"][i], inst["x_ref"][i], inst["path"][i], inst["lam"][i], u0[i])
           for i in range(n)]
    ok = np.array([s in ("Solve_Succeeded", "Solved_To_Acceptable_Level") for _, s, _ in out])
    j_ip, _, _, dc_ip = bench.evaluate(config, inst, np.stack([u for u, _, _ in out]))
    gap = bench.cost_gap(j_ours, j_ip)[ok]
    assert ok.sum() >= 15  # the instances are mostly feasible, so the comparison means something
    # Control constraints hold exactly (projection) in float32, for every instance.
    assert box.max() <= 1e-6 and curv.max() <= 1e-6
    # Cost: the median target of the benchmark; the tail is reported by the benchmark, not asserted.
    assert np.median(gap) <= 1e-2
    # d_C to 1e-3 d_max on the instances IPOPT solves, allowing the few local-minimum misses that
    # the benchmark reports (a projected first-order method cannot always flip the sign of v).
    feasible_ours = dc[ok] <= 1e-3 * config.d_max_mm
    assert feasible_ours.mean() >= 0.8
    assert dc_ip[ok].max() <= 1e-3 * config.d_max_mm  # the reference itself is feasible there
