"""endojax.metrics against hand-computed examples."""

import math

import numpy as np
import pytest

from endojax import metrics as M


def test_success_rate_and_path_ratio():
    assert M.success_rate([1, 0, 1, 1]) == {"rate": 0.75, "k": 3, "n": 4}
    assert math.isnan(M.success_rate([])["rate"])
    # 100 mm to go at the start: 25 mm left -> 0.75; at the target -> 1; moved back -> negative.
    np.testing.assert_allclose(M.path_ratio([25.0, 0.0, 110.0], [100.0, 100.0, 100.0]), [0.75, 1.0, -0.1])


def test_mean_std_steps_and_reduction():
    assert M.mean_std([1.0, 3.0]) == {"mean": 2.0, "std": 1.0, "n": 2}
    assert M.mean_std([1.0, 3.0, 100.0], mask=[True, True, False])["mean"] == 2.0
    assert M.mean_std([], mask=None)["n"] == 0
    np.testing.assert_array_equal(M.steps_of_successes([10, 20, 30], [1, 0, 1]), [10, 30])
    assert M.relative_reduction(70.0, 100.0) == pytest.approx(0.3)
    assert math.isnan(M.relative_reduction(1.0, 0.0))


def test_welch_t_test_by_hand():
    a, b = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0]
    # mean 2.5, var (ddof 1) 5/3, n 4; mean 4, var 4, n 3.
    va, vb = (5 / 3) / 4, 4 / 3
    t = (2.5 - 4.0) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / 3 + vb**2 / 2)
    r = M.welch_t_test(a, b)
    assert r["t"] == pytest.approx(t, rel=1e-12)
    assert r["df"] == pytest.approx(df, rel=1e-12)
    from scipy import stats

    assert r["p"] == pytest.approx(2 * stats.t.sf(abs(t), df), rel=1e-9)
    assert 0.0 < r["p"] < 1.0
    assert math.isnan(M.welch_t_test([1.0], [1.0, 2.0])["p"])  # too few values
    assert math.isnan(M.welch_t_test([1.0, 1.0], [2.0, 2.0])["p"])  # no variance


def test_normalised_scores():
    np.testing.assert_allclose(M.normalised_scores([0.2, 0.6, 1.0]), [0.0, 0.5, 1.0])
    np.testing.assert_allclose(M.normalised_scores([10.0, 20.0, 30.0], higher_is_better=False), [1.0, 0.5, 0.0])
    np.testing.assert_allclose(M.normalised_scores([3.0, 3.0]), [1.0, 1.0])
    s = M.normalised_scores([1.0, np.nan, 2.0])
    assert s[0] == 0.0 and math.isnan(s[1]) and s[2] == 1.0


def test_align_by_arclength_and_time():
    # A rollout that pauses at x = 1 for two steps: by time the middle sample sits in the pause,
    # by arc length it sits half-way along the path (x = 1.5).
    tr = np.array([[[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [3, 0, 0]]], float)
    by_s = M.align_trajectories(tr, [5], n_samples=3, align="arclength")
    np.testing.assert_allclose(by_s[0, :, 0], [0.0, 1.5, 3.0])
    by_t = M.align_trajectories(tr, [5], n_samples=3, align="time")
    np.testing.assert_allclose(by_t[0, :, 0], [0.0, 1.0, 3.0])
    # Only the first `length` points count (the rest is padding of a finished episode).
    padded = np.concatenate([tr, np.full((1, 2, 3), 99.0)], axis=1)
    np.testing.assert_allclose(M.align_trajectories(padded, [5], 3), by_s)
    with pytest.raises(ValueError):
        M.align_trajectories(tr, [9], 3)


def test_spread_and_lateral_width_of_parallel_lines():
    # Two straight rollouts along x, offset by +-1 mm in y and +-2 mm in z: the mean is the x axis,
    # the deviations are (0, +-1, +-2) everywhere.
    x = np.linspace(0.0, 10.0, 11)
    a = np.stack([x, np.ones(11), 2 * np.ones(11)], -1)
    b = np.stack([x, -np.ones(11), -2 * np.ones(11)], -1)
    aligned = M.align_trajectories(np.stack([a, b]), [11, 11], n_samples=6)
    spread = M.spread_about_mean(aligned)
    np.testing.assert_allclose(spread["sigma"], [0.0, 1.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(spread["mean_trajectory"][:, 1:], 0.0, atol=1e-12)
    w = M.lateral_widths(aligned)
    assert w["xy"] == pytest.approx(1.0) and w["xz"] == pytest.approx(2.0)
    assert w["3d"] == pytest.approx(math.sqrt(5.0))


def test_lateral_width_ignores_along_axis_shifts():
    # Deviations along the navigation axis (x) are not lateral: two rollouts with x offsets of
    # +-0.5 mm and no y/z offset have sigma_x = 0.5 but zero lateral width.
    x = np.linspace(0.0, 10.0, 11)
    a = np.stack([x + 0.5, 0 * x, 0 * x], -1)[None]
    b = np.stack([x - 0.5, 0 * x, 0 * x], -1)[None]
    aligned = np.concatenate([a, b])  # already aligned sample by sample
    assert M.spread_about_mean(aligned)["sigma"][0] == pytest.approx(0.5)
    w = M.lateral_widths(aligned)
    assert w["xy"] == pytest.approx(0.0, abs=1e-12) and w["3d"] == pytest.approx(0.0, abs=1e-12)


def test_pca_and_visitation_stats():
    # Four points on a rectangle 4 x 2 rotated by 30 degrees in the x-y plane (z = 0):
    # principal stds 2 and 1 (population), whatever the rotation.
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    rect = np.array([[2, 1], [2, -1], [-2, 1], [-2, -1]], float) @ np.array([[c, s], [-s, c]])
    stds, axes = M.pca_stds(rect)
    np.testing.assert_allclose(stds, [2.0, 1.0], atol=1e-12)
    assert abs(axes[:, 0] @ np.array([c, s])) == pytest.approx(1.0)
    pts = np.concatenate([rect, np.zeros((4, 1))], 1) + np.array([5.0, 5.0, 5.0])
    v = M.visitation_stats(pts)
    np.testing.assert_allclose(v["sigma"], np.sqrt([4 * c * c + s * s, 4 * s * s + c * c, 0.0]), atol=1e-12)
    assert v["width_xy"] == pytest.approx(1.0) and v["width_3d"] == pytest.approx(1.0)
    np.testing.assert_allclose(v["pca_3d"], [2.0, 1.0, 0.0], atol=1e-7)


def test_trajectory_consistency_keys_and_values():
    x = np.linspace(0.0, 10.0, 11)
    a = np.stack([x, np.ones(11), 0 * x], -1)
    b = np.stack([x, -np.ones(11), 0 * x], -1)
    tr = np.stack([a, b])
    r = M.trajectory_consistency(tr, [11, 11], n_samples=11)
    assert r["align"] == "arclength" and r["n_rollouts"] == 2
    assert r["sigma_y"] == pytest.approx(1.0) and r["sigma_x"] == pytest.approx(0.0, abs=1e-12)
    assert r["sigma_w_xy"] == pytest.approx(1.0) and r["sigma_w_xz"] == pytest.approx(0.0, abs=1e-12)
    # Pooled cloud: x uniform on 0..10 (std sqrt(10)), y = +-1 (std 1).
    assert r["visit_sigma_x"] == pytest.approx(math.sqrt(10.0)) and r["visit_sigma_y"] == pytest.approx(1.0)
    assert r["visit_w_xy"] == pytest.approx(1.0)
