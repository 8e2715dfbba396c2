"""The generalisation row's held-out arches (`evaluation.held_out_bank`): generated from their own seed,
none of them the default (training) arch or an arch of train.py's randomised bank, and an env on them
serves the experiments' three targets. (compare_anatomies' --quick test skips the row: two more
compiled programs; this checks what the row is evaluated on, without compiling.)
"""

import numpy as np
import pytest

from endojax import evaluation as E
from endojax.anatomy.arch import ARCH_TYPES, ArchConfig, make_arch


@pytest.mark.parametrize("quick", [True, False])
def test_held_out_arches_are_never_training_arches(quick, train_bank):
    preset = E.experiment_preset(quick)
    bank, configs = E.held_out_bank(preset)
    assert len(configs) == preset.held_out_arches == bank.insertion_point_mm.shape[0]
    training = [ArchConfig(), *train_bank[0]]
    assert len(training) == 65
    assert not set(configs) & set(training)
    # distinct geometry too, not only distinct configs: no held-out centreline equals a training one
    held = [np.asarray(make_arch(c).node_pos_mm) for c in configs]
    for c in training:
        t = np.asarray(make_arch(c).node_pos_mm)
        assert all(h.shape != t.shape or not np.allclose(h, t, atol=0.5) for h in held), c
    # the bank cycles the arch types, so the row is not one anatomy family
    assert len({c.arch_type for c in configs}) == min(len(configs), len(ARCH_TYPES))


def test_env_on_the_held_out_bank_serves_the_three_targets(quick_preset_exact_lumen):
    preset = quick_preset_exact_lumen
    bank, _ = E.held_out_bank(preset)
    env = E.experiment_env(preset, bank)
    assert env.banked and env.n_anatomies == preset.held_out_arches
    ids = np.asarray(env.target_ids_of(E.TARGETS))
    assert len(set(ids.tolist())) == len(E.TARGETS)
