"""scan_until_done against the full lax.scan it replaces."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.early_exit import scan_until_done


def _episodes(end_steps):
    """A batch of counters: lane b counts up until step end_steps[b] and is frozen after."""
    ends = jnp.asarray(end_steps, jnp.int32)

    def step(carry, t):
        x, running = carry
        x = jnp.where(running, x + (t + 1).astype(jnp.float32) * 0.5, x)
        running = running & (t + 1 < ends)
        return (x, running), (x, t)

    init = (jnp.zeros(ends.shape), jnp.ones(ends.shape, bool))
    return step, init


@pytest.mark.parametrize("length,chunk", [(20, 5), (20, 3), (7, 10), (13, 1)])
def test_matches_full_scan_and_stops_after_the_chunk_that_ends_all(length, chunk):
    step, init = _episodes([4, 7, 2])
    ref_carry, ref_out = jax.lax.scan(step, init, jnp.arange(length))
    carry, out, steps_run = jax.jit(lambda c: scan_until_done(step, c, length, lambda c: c[1], chunk))(init)
    np.testing.assert_array_equal(carry[0], ref_carry[0])
    np.testing.assert_array_equal(carry[1], ref_carry[1])
    np.testing.assert_array_equal(out[0], ref_out[0])  # rows after the stop repeat the frozen state
    assert out[0].shape == (length, 3)
    c = min(chunk, length)
    assert int(steps_run) == min(length, -(-7 // c) * c)  # the last episode ends after step 7
    # the step-index output: computed rows are the step indices, the rest repeat the last computed one
    t = np.asarray(out[1])
    n = int(steps_run)
    np.testing.assert_array_equal(t[:n], np.arange(n))
    assert np.all(t[n:] == n - 1)


def test_runs_to_the_limit_when_an_episode_never_ends():
    step, init = _episodes([3, 1000])
    length = 23  # not a whole number of chunks: the last chunk's extra steps must change nothing
    ref_carry, ref_out = jax.lax.scan(step, init, jnp.arange(length))
    carry, out, steps_run = scan_until_done(step, init, length, lambda c: c[1], chunk=5)
    assert int(steps_run) == length
    np.testing.assert_array_equal(carry[0], ref_carry[0])
    np.testing.assert_array_equal(out[0], ref_out[0])
    np.testing.assert_array_equal(out[1], np.arange(length))


def test_step_is_traced_once():
    # The output shapes and the scan share one trace of the step (an env step is seconds of tracing).
    calls = []
    step, init = _episodes([3, 5])

    def counted(carry, t):
        calls.append(t)
        return step(carry, t)

    jax.jit(lambda c: scan_until_done(counted, c, 12, lambda c: c[1], chunk=5)).trace(init)
    assert len(calls) == 1
