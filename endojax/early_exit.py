"""A fixed-length ``lax.scan`` of episode steps that stops once every episode in the batch has ended.

Evaluation rollouts freeze finished episodes and run every lane to the step limit, so a block whose
episodes all end early (a good policy reaches its target in half the limit) kept paying for the rest.
:func:`scan_until_done` runs the same step in chunks of ``chunk`` steps inside a ``lax.while_loop`` and
stops after the first chunk that leaves no episode running. Where the step freezes a finished episode's
state, that state equals the full scan's, and so do per-step outputs computed from it: their rows after
the stop repeat the last row computed, which is what the frozen steps would have output. Parts of the
carry that keep changing after an episode ends (e.g. a policy's recurrent state, which no result reads)
stop where the loop stops.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp


def scan_until_done(step: Callable[[Any, jax.Array], tuple[Any, Any]], init: Any, length: int,
                    running: Callable[[Any], jax.Array], chunk: int = 10) -> tuple[Any, Any, jax.Array]:
    """``lax.scan(step, init, jnp.arange(length))``, stopped early once ``running(carry)`` has no True entry.

    step: (carry, t () int32) -> (carry, out), as for ``lax.scan`` over the step index.
    running: carry -> (B,) bool, the episodes still running; checked after each chunk of ``chunk`` steps.
    Returns (carry, outs, steps_run): outs stacked along a leading axis of ``length`` (rows from
    ``steps_run`` on repeat row ``steps_run - 1``), steps_run () int32 the steps actually taken (a whole
    number of chunks, at most ``length``).
    """
    length, chunk = int(length), max(1, min(int(chunk), int(length)))
    n_chunks = math.ceil(length / chunk)
    # One trace of `step` serves both the output shapes below and the scan: a jitted function is traced
    # once per argument shapes (a plain `eval_shape(step)` traced it a second time: half of an evaluation
    # rollout's ~27 s trace on the 2-core CPU). The nested jit is inlined by XLA: the same program.
    step = jax.jit(step)

    def guarded(carry, t):  # the last chunk may run past `length`: those steps change nothing
        new, out = step(carry, t)
        keep = t < length
        return jax.tree.map(lambda n, o: jnp.where(keep, n, o), new, carry), out

    body_step = step if length % chunk == 0 else guarded

    out_shape = jax.eval_shape(step, init, jnp.zeros((), jnp.int32))[1]
    bufs = jax.tree.map(lambda s: jnp.zeros((n_chunks * chunk,) + s.shape, s.dtype), out_shape)

    def body(loop):
        i, carry, bufs = loop
        carry, outs = jax.lax.scan(body_step, carry, i * chunk + jnp.arange(chunk, dtype=jnp.int32))
        bufs = jax.tree.map(lambda b, o: jax.lax.dynamic_update_slice_in_dim(b, o, i * chunk, axis=0), bufs, outs)
        return i + 1, carry, bufs

    def cond(loop):
        i, carry, _ = loop
        return (i < n_chunks) & jnp.any(running(carry))

    i, carry, bufs = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), init, bufs))
    steps_run = jnp.minimum(i * chunk, length)
    rows = jnp.arange(n_chunks * chunk)

    def fill(b):  # rows never computed repeat the last computed one
        last = jax.lax.dynamic_index_in_dim(b, jnp.maximum(steps_run - 1, 0), axis=0, keepdims=True)
        mask = (rows < steps_run).reshape((-1,) + (1,) * (b.ndim - 1))
        return jnp.where(mask, b, last)[:length]

    return carry, jax.tree.map(fill, bufs), steps_run
