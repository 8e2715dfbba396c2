"""experiments/bench_env.py's stress bookkeeping: the failure histograms and their sums over calls."""

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest


@pytest.fixture(scope="module")
def bench_env(experiment_script):
    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(Path(__file__).parents[1] / "experiments"))  # for experiments_common
        yield experiment_script("bench_env")


def test_failures_are_binned_by_value_with_open_end_bins(bench_env):
    edges = (10, 25, 50)
    values = jnp.asarray([3.0, 10.0, 24.9, 25.0, 49.0, 50.0, 400.0, 12.0])
    failed = jnp.asarray([1, 1, 1, 1, 0, 1, 1, 0])  # the 49 and the 12 did not fail
    counts = np.asarray(bench_env.binned_counts(values, failed, edges))
    np.testing.assert_array_equal(counts, [1, 2, 1, 2])  # <10 | 10-25 | 25-50 | >=50
    assert bench_env.histogram_text({"edges": list(edges), "counts": counts.tolist()}, " mm") == (
        "<10 mm: 1, 10-25 mm: 2, 25-50 mm: 1, >=50 mm: 2")


def test_call_totals_add_up_and_the_deepest_penetration_is_a_maximum(bench_env):
    def call(failures, pen, by_step):
        return {"failures": jnp.float32(failures), "episodes_ended": jnp.float32(1), "failures_nonfinite": jnp.float32(0),
                "penetration_max_ok_mm": jnp.float32(pen), "by_step": jnp.asarray(by_step, jnp.float32),
                "by_inserted": jnp.asarray([failures, 0.0], jnp.float32)}

    acc = bench_env._accumulate(None, call(2, 0.75, [1, 1, 0]))
    acc = bench_env._accumulate(acc, call(1, 0.5, [0, 0, 1]))
    assert acc["failures"] == 3 and acc["episodes_ended"] == 2
    assert acc["penetration_max_ok_mm"] == 0.75
    rec = bench_env._totals_record(acc)
    assert rec["failures_by_episode_step"]["counts"] == [1, 1, 1]
    assert rec["failures_by_inserted_mm"]["counts"] == [3, 0]
    assert rec["failures_by_episode_step"]["edges"] == list(bench_env.STEP_EDGES)


def test_trace_attributes_the_env_rollouts_kernels_to_every_physics_stage(bench_env):
    """`bench_env.py --trace` on a 4-segment wire (1 env, 1 control step): the named scopes survive vmap, the
    substep scan and jit, so each physics stage owns kernels, and the counts are per call of the program."""
    from endojax.env.navigation import make_env
    from endojax.sim.physics import PHYSICS_SCOPES

    env = make_env(n_body=2, n_tip=2, sdf="grid", sdf_grid_spacing_mm=1.0)
    p = bench_env.trace_profile(env, batch=1, steps=1, calls=1)
    assert set(p.by_scope) == set(PHYSICS_SCOPES) | {"other"}
    assert all(p.launches_by_scope[s] >= env.substeps for s in PHYSICS_SCOPES)  # each stage runs every substep
    assert sum(p.launches_by_scope.values()) == p.kernels_per_call > 100 * env.substeps
    assert p.wall_us > 0 and p.top_ops[0]["us"] >= p.top_ops[-1]["us"]
