"""Procedural arches: determinism, branching patterns, targets inside the lumen."""

import jax.numpy as jnp
import numpy as np
import pytest

from endojax.anatomy.arch import ARCH_TYPES, TARGET_NAMES, ArchConfig, arch_branches, make_arch, make_bank, random_configs
from endojax.anatomy.vessel import VesselError, sdf


def test_same_seed_same_arrays_different_seed_differs():
    a, b = make_arch(ArchConfig(seed=7)), make_arch(ArchConfig(seed=7))
    c = make_arch(ArchConfig(seed=8))
    np.testing.assert_array_equal(np.asarray(a.node_pos_mm), np.asarray(b.node_pos_mm))
    np.testing.assert_array_equal(np.asarray(a.geo_mm), np.asarray(b.geo_mm))
    assert not np.array_equal(np.asarray(a.node_pos_mm), np.asarray(c.node_pos_mm))


@pytest.mark.parametrize("arch_type", ARCH_TYPES)
def test_branching_order_matches_type(arch_type):
    branches, _ = arch_branches(ArchConfig(arch_type=arch_type, seed=3))
    by = {b.name: b for b in branches}
    assert by["bct"].parent == "aorta" and by["lsa"].parent == "aorta"
    assert by["rcca"].parent == "bct" and by["rsa"].parent == "bct"
    aorta_n = len(by["aorta"].points_mm)
    # Along the aorta from the insertion side: LSA, then LCCA (type I), then BCT.
    assert by["lsa"].parent_index < by["bct"].parent_index < aorta_n
    lcca = by["lcca"]
    if arch_type == "I":
        assert lcca.parent == "aorta"
        assert by["lsa"].parent_index < lcca.parent_index < by["bct"].parent_index
    else:
        assert lcca.parent == "bct"
        bct = by["bct"].points_mm
        along = np.sum(np.linalg.norm(np.diff(bct[: lcca.parent_index + 1], axis=0), axis=1))
        if arch_type == "II":
            assert along == 0.0  # common origin with the BCT
        else:
            assert 12.0 <= along <= 28.0  # leaves the BCT itself


@pytest.mark.parametrize("arch_type", ARCH_TYPES)
def test_targets_inside_lumen_and_radii_plausible(arch_type):
    for seed in range(3):
        tree = make_arch(ArchConfig(arch_type=arch_type, seed=seed))
        assert tree.target_names == TARGET_NAMES
        assert bool(jnp.all(sdf(tree, tree.target_pos_mm) < 0.0))
        r = np.asarray(tree.node_radius_mm)
        aorta = np.asarray(tree.node_branch) == tree.branch_names.index("aorta")
        assert 10.0 <= r[aorta].min() and r[aorta].max() <= 17.0
        others = ~aorta & (np.asarray(tree.node_branch) > 1)
        assert 3.0 <= r[others].min() and r[others].max() <= 7.0
        assert bool(jnp.all(tree.target_path_len_mm > 50.0))


def test_scaling_parameters_act():
    base = make_arch(ArchConfig(seed=1, jitter_mm=0.0))
    wide = make_arch(ArchConfig(seed=1, jitter_mm=0.0, scale_xy=1.2, scale_diameter=0.8))
    ext = lambda t: np.ptp(np.asarray(t.node_pos_mm)[:, 0])
    assert ext(wide) == pytest.approx(1.2 * ext(base), rel=0.05)
    # Radii scale exactly at the aorta's first node (arc positions move with scale_xy elsewhere).
    assert float(wide.node_radius_mm[3]) == pytest.approx(0.8 * float(base.node_radius_mm[3]), rel=1e-5)


def test_bank_of_random_arches():
    cfgs = random_configs(6, seed=0)
    assert [c.arch_type for c in cfgs] == list(ARCH_TYPES) * 2
    bank = make_bank(cfgs)
    assert bank.seg_a_mm.shape[0] == 6 and bank.target_pos_mm.shape == (6, 5, 3)


def test_bad_config_refused():
    with pytest.raises(VesselError, match="unknown arch type 'III'"):
        make_arch(ArchConfig(arch_type="III"))
    with pytest.raises(VesselError, match="scale_z must be > 0"):
        make_arch(ArchConfig(scale_z=0.0))


@pytest.mark.parametrize("arch_type", ARCH_TYPES)
def test_neighbouring_great_vessels_are_separate_lumens(arch_type):
    """The LSA's lumen stays MIN_SEPTUM_MM clear of the next vessel along the arch (no figure-8 double lumen).

    Type I seed 0 (the default arch) overlapped by 0.8 mm before the check, and every pushed wire hooked the
    knife-edge septum between the two lumens 5 mm above the aortic roof (docs/training.md).
    """
    from endojax.anatomy.arch import MIN_SEPTUM_MM, septum_mm

    for seed in range(6):
        by = {b.name: b for b in arch_branches(ArchConfig(arch_type=arch_type, seed=seed))[0]}
        neighbour = by["lcca"] if by["lcca"].parent == "aorta" else by["bct"]
        assert septum_mm(by["lsa"], neighbour, by["aorta"]) >= MIN_SEPTUM_MM
    if arch_type == "I":  # the unchecked layout of the default arch really overlaps: the check is not vacuous
        by = {b.name: b for b in arch_branches(ArchConfig())[0]}
        lsa, aorta = by["lsa"], by["aorta"]
        k = lsa.parent_index + 1  # where the jittered ostium fell before the LSA was moved
        from endojax.anatomy.vessel import Branch

        unmoved = Branch("lsa", lsa.points_mm - aorta.points_mm[lsa.parent_index] + aorta.points_mm[k], lsa.radii_mm,
                         parent="aorta", parent_index=k)
        assert septum_mm(unmoved, by["lcca"], aorta) < 0.0
