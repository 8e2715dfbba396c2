"""The training time box (`agents.train.time_box_allows_next_chunk`): a run stops before a chunk that
would end past its budget, so the final checkpoint is written within it.

The loop is `evaluation._run_chunks` (the experiments' time-boxed training) driven by a fake chunk on a
fake clock: no JAX program to compile.
"""

import types

import numpy as np

from endojax import evaluation as E
from endojax.agents import checkpoint as ckpt
from endojax.agents.train import time_box_allows_next_chunk


def test_the_rule():
    assert time_box_allows_next_chunk(1e9, 1e9, None)  # no box
    assert time_box_allows_next_chunk(423.0, 20.0, 450.0)
    # The H100 run that overran its 450 s box: a chunk of 80.7 s started at 423 s.
    assert not time_box_allows_next_chunk(423.0, 80.7, 450.0)
    assert not time_box_allows_next_chunk(450.0, 0.0, 450.0)


class _Clock:
    def __init__(self):
        self.now = 0.0

    def perf_counter(self):
        return self.now


def _run(monkeypatch, tmp_path, budget_s, durations):
    """_run_chunks with chunks that take `durations` s each (then 10 s); returns (result, chunk end times,
    save times)."""
    clock = _Clock()
    monkeypatch.setattr(E, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    saves = []

    def fake_save(folder, state, **kw):
        saves.append(clock.now)
        return folder / "checkpoints" / f"{int(state.env_steps)}"

    monkeypatch.setattr(ckpt, "save_checkpoint", fake_save)
    ends = []

    def chunk(state):
        n = len(ends)
        clock.now += durations[n] if n < len(durations) else 10.0
        ends.append(clock.now)
        steps = int(state.env_steps) + 100
        return types.SimpleNamespace(env_steps=np.asarray(steps)), {"env_steps": steps, "grad_steps": 0, "episodes": 0}

    config = types.SimpleNamespace(total_env_steps=10_000, checkpoint_every_chunks=0, checkpoint_replay=True,
                                   keep_checkpoints=2)
    state = types.SimpleNamespace(env_steps=np.asarray(0))
    res = E._run_chunks(chunk, state, [tmp_path], [{}], config, 0.0, budget_s, 0.0, stacked=False)
    return res, ends, saves


def test_training_stops_before_a_chunk_that_would_overrun(monkeypatch, tmp_path):
    # First chunk 25 s (compilation), then 10 s each, box 60 s: chunks end at 25, 35, 45, 55; a fifth would
    # end at 65. The former rule (stop once past the box) ran it.
    res, ends, saves = _run(monkeypatch, tmp_path, 60.0, [25.0])
    assert ends == [25.0, 35.0, 45.0, 55.0]
    assert saves == [55.0]  # the final checkpoint, within the box
    assert res[0]["env_steps"] == 400 and not res[0]["finished"]


def test_a_slower_chunk_moves_the_stop_earlier(monkeypatch, tmp_path):
    # A 20 s chunk ending at 40 s predicts 60 s: not within a 55 s box.
    res, ends, _ = _run(monkeypatch, tmp_path, 55.0, [10.0, 10.0, 20.0])
    assert ends == [10.0, 20.0, 40.0]


def test_no_box_runs_to_the_total(monkeypatch, tmp_path):
    res, ends, saves = _run(monkeypatch, tmp_path, None, [])
    assert len(ends) == 100 and res[0]["finished"] and len(saves) == 1
