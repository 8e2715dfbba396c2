"""One policy per target, trained together (`evaluation.train_targets_with_budget`, built on
`agents.seeds.make_variant_train` and `NavigationEnv.with_target_ids`): each member's environments
draw only its target, each target gets a standard run folder, and a second call resumes them.

On the quick experiment env (7-segment wire) with two targets, two chunks and then a third, every
call with one trainer (`make_targets_train`: traced and compiled once).
"""

import json
import shutil

import numpy as np
import pytest

from endojax import evaluation as E
from endojax.agents import checkpoint as ckpt

TARGETS = ("bct", "lsa")
NAME = "NavigationEnv(test)"


@pytest.fixture(scope="module")
def quick(quick_experiments):
    """The quick experiment env of the session (tests/conftest.py: built once, with its 0.5 mm grid SDF)."""
    return quick_experiments.env, quick_experiments.preset.train_config("sac")


def _leaves(folder):
    """{pytree path: array} of the latest checkpoint's state (no trainer to build for a template)."""
    return ckpt.restore_leaves(ckpt.latest_checkpoint(folder), (".collector.env_state.info", ".agent.params",
                                                                ".grad_steps"))


def test_each_target_trains_its_own_policy_and_resumes(quick, tmp_path):
    env, config = quick
    chunk = config.env_steps_per_chunk
    trainer = E.make_targets_train(env, config, TARGETS)
    run = lambda n: E.train_targets_with_budget(env, config.replace(total_env_steps=n * chunk), tmp_path, TARGETS,
                                                env_name=NAME, trainer=trainer)
    with pytest.raises(ValueError, match="another env, config or set of targets"):
        E.train_targets_with_budget(env, config, tmp_path, TARGETS[::-1], trainer=trainer)
    with pytest.raises(ValueError, match="another env, config or set of targets"):
        E.train_targets_with_budget(env, config.replace(gamma=0.9), tmp_path, TARGETS, trainer=trainer)
    first = run(2)
    assert set(first) == set(TARGETS)
    assert all(r["finished"] and r["env_steps"] == 2 * chunk for r in first.values())
    ids = np.asarray(env.target_ids_of(TARGETS))
    with pytest.raises(ValueError, match="unknown"):
        env.target_ids_of(("aorta_root",))
    states = {}
    for t, tid in zip(TARGETS, ids):
        leaves, manifest = _leaves(tmp_path / t)
        assert int(manifest["env_steps"]) == 2 * chunk and manifest["env"]["name"] == f"{NAME} [{t}]"
        # every environment of this member draws this member's target only
        np.testing.assert_array_equal(leaves[".collector.env_state.info['target']"], tid)
        states[t] = leaves
    # updates ran (learning starts after the first chunk) on different data: the policies differ
    assert int(states["bct"][".grad_steps"]) > 0
    params = [k for k in states["bct"] if k.startswith(".agent.params")]
    assert params and any(not np.array_equal(states["bct"][k], states["lsa"][k]) for k in params)

    # finished runs are left alone; a larger total resumes both from their checkpoints
    assert all(r["wall_clock_s"] == 0.0 for r in run(2).values())
    more = run(3)
    assert all(r["env_steps"] == 3 * chunk for r in more.values())
    for t in TARGETS:
        recs = [json.loads(x) for x in (tmp_path / t / "metrics.jsonl").read_text().splitlines()]
        assert [r["env_steps"] for r in recs] == [chunk, 2 * chunk, 3 * chunk]
    pol = E.load_policy_params(tmp_path / "lsa")
    assert pol.spec.gaussian

    # a folder set where one target lost its checkpoints is refused, not silently restarted
    for p in ckpt.list_checkpoints(tmp_path / "lsa"):
        shutil.rmtree(p)
    with pytest.raises(ckpt.CheckpointError, match=r"\['lsa'\] have no checkpoint"):
        run(4)

