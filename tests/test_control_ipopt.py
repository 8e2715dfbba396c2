"""A small version of experiments/bench_nmpc.py: our NMPC against CasADi + IPOPT on the same problem.

Asserts what the benchmark claims, on 30 of its random feasible instances (another seed): control
constraints to 1e-6, d_C to 1e-3 d_max on every instance, median cost gap <= 1% and at least 90%
of the instances within 5% of the best of three IPOPT solves (the p95 target, with room for the
sampling of 30 instances).
"""

import importlib.util
import pathlib

import numpy as np
import pytest

pytest.importorskip("casadi")

from endojax.control import nmpc  # noqa: E402

_BENCH = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "bench_nmpc.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_nmpc", _BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_matches_ipopt_on_thirty_instances(bench):
    config = nmpc.default_config()
    n, m = 30, 32
    inst = bench.make_instances(7, n, config, m)
    xs, w = bench.device_args(inst, config)
    sol, _ = bench.step_fn(config)(*xs, bench.cold_batch(config, n), w)  # float32, as in the benchmark
    j_ours, box, curv, dc = bench.evaluate(config, inst, np.asarray(sol.u))
    ip = bench.run_ipopt(config, inst, m)
    assert ip["ok"].sum() >= n - 2  # the instances are feasible by construction; IPOPT finds that
    gap = bench.cost_gap(j_ours, ip["j"])[ip["ok"]]
    # Control constraints hold exactly (projection) in float32, for every instance; d_C too.
    assert box.max() <= 1e-6 and curv.max() <= 1e-6
    assert dc.max() <= 1e-3 * config.d_max_mm
    assert np.median(gap) <= 1e-2
    assert np.mean(gap <= 5e-2) >= 0.9
