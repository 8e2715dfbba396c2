"""Evaluation metrics of the paper's experiments (host-side numpy; scipy for the t-test).

Units: positions in mm, steps in control steps. Every function takes plain arrays, so the
numbers in a results file can be recomputed from the arrays saved next to it.

Episode metrics
  success_rate, path_ratio, mean_std, steps_of_successes, relative_reduction, welch_t_test,
  normalised_scores (1 = best, for the lambda heatmap).

Trajectory consistency (N rollouts from one start to one goal)
  Trajectories have different lengths (episodes end on arrival), so they are first resampled
  onto K common points (`align_trajectories`): by **arc length** (point k of every rollout lies
  at the fraction k / (K - 1) of that rollout's own path length; the default, so that a rollout
  that pauses is compared where it is, not when) or by **normalised time** (fraction of the
  episode's duration). Then

  * `spread_about_mean`: per-axis RMS deviation from the mean trajectory,
    sigma_a = sqrt(mean_{n,k} (p_nk,a - m_k,a)^2), a in (x, y, z);
  * `lateral_widths`: the navigation axis of a plane (xy, xz) or of 3D is the first principal
    axis of the mean trajectory's points (PCA); the lateral width is the RMS deviation from the
    mean trajectory across that axis (the 1 remaining direction in a plane, the 2 in 3D:
    sigma_w = sqrt(mean_{n,k} |P_perp (p_nk - m_k)|^2));
  * `visitation_stats`: the paper-style spread of the pooled tip positions (all rollouts, all
    steps) - per-axis standard deviation and the principal standard deviations (PCA) of the
    cloud, whose minor ones are its lateral widths. This measures the extent of the visited
    region (it contains the path's own length), not the rollout-to-rollout variation.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

AXES = ("x", "y", "z")
PLANES = {"xy": (0, 1), "xz": (0, 2)}


# ----------------------------------------------------------------------------- episodes
def success_rate(success) -> dict:
    """{"rate", "k", "n"} of a (n,) array of 0/1 (or bool) successes; rate = k / n (nan if n = 0)."""
    s = np.asarray(success, np.float64).ravel() > 0.5
    n = int(s.size)
    k = int(s.sum())
    return {"rate": k / n if n else float("nan"), "k": k, "n": n}


def path_ratio(remaining_mm, initial_mm) -> np.ndarray:
    """1 - remaining / initial geodesic path length to the target (1 at the target, 0 at the start)."""
    remaining = np.asarray(remaining_mm, np.float64)
    initial = np.asarray(initial_mm, np.float64)
    return 1.0 - remaining / np.maximum(initial, 1e-6)


def mean_std(values, mask=None) -> dict:
    """{"mean", "std", "n"} of the values where mask (population std, ddof = 0; nan if empty)."""
    v = np.asarray(values, np.float64).ravel()
    if mask is not None:
        v = v[np.asarray(mask, bool).ravel()]
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def steps_of_successes(steps, success) -> np.ndarray:
    """The episode lengths (control steps) of the successful episodes only."""
    s = np.asarray(success, np.float64).ravel() > 0.5
    return np.asarray(steps, np.float64).ravel()[s]


def relative_reduction(ours: float, baseline: float) -> float:
    """(baseline - ours) / baseline: 0.293 means 29.3% fewer (nan if the baseline is 0 or nan)."""
    if not np.isfinite(baseline) or baseline == 0 or not np.isfinite(ours):
        return float("nan")
    return float((baseline - ours) / baseline)


def welch_t_test(a, b) -> dict:
    """Welch's unequal-variance t-test of mean(a) != mean(b) (two-sided, scipy.stats.ttest_ind).

    Returns {"t", "p", "df", "n_a", "n_b", "mean_a", "mean_b"}; t, p and df are nan when a
    sample has fewer than 2 values or both have zero variance (no test is possible).
    """
    from scipy import stats

    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    out = {"n_a": int(a.size), "n_b": int(b.size),
           "mean_a": float(a.mean()) if a.size else float("nan"),
           "mean_b": float(b.mean()) if b.size else float("nan"),
           "t": float("nan"), "p": float("nan"), "df": float("nan")}
    if a.size < 2 or b.size < 2:
        return out
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    if va + vb == 0:
        return out
    res = stats.ttest_ind(a, b, equal_var=False)
    # Welch-Satterthwaite degrees of freedom (scipy does not return them in every version).
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    out.update(t=float(res.statistic), p=float(res.pvalue), df=float(df))
    return out


def normalised_scores(values, higher_is_better: bool = True) -> np.ndarray:
    """Min-max normalised scores in [0, 1] with 1 = best (all 1 if every value is equal; nan stays nan)."""
    v = np.asarray(values, np.float64)
    finite = np.isfinite(v)
    out = np.full(v.shape, np.nan)
    if not finite.any():
        return out
    lo, hi = v[finite].min(), v[finite].max()
    if hi == lo:
        out[finite] = 1.0
        return out
    s = (v - lo) / (hi - lo)
    out[finite] = (s if higher_is_better else 1.0 - s)[finite]
    return out


# ----------------------------------------------------------------------------- trajectories
def _resample_one(points: np.ndarray, n_samples: int, align: str) -> np.ndarray:
    """(L, D) valid points of one trajectory -> (n_samples, D) at equal fractions of arc length or time."""
    L = points.shape[0]
    if L == 1:
        return np.repeat(points, n_samples, axis=0)
    if align == "arclength":
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        if s[-1] <= 0.0:  # never moved: all samples at the start
            return np.repeat(points[:1], n_samples, axis=0)
        # Keep strictly increasing abscissae: drop points where the tip did not move.
        keep = np.concatenate([[True], seg > 0.0])
        s, points = s[keep] / s[-1], points[keep]
    elif align == "time":
        s = np.linspace(0.0, 1.0, L)
    else:
        raise ValueError(f"align must be 'arclength' or 'time', got {align!r}")
    q = np.linspace(0.0, 1.0, n_samples)
    return np.stack([np.interp(q, s, points[:, d]) for d in range(points.shape[1])], axis=1)


def align_trajectories(trajectories, lengths, n_samples: int = 100, align: str = "arclength") -> np.ndarray:
    """Resample N trajectories onto n_samples common points.

    Args:
      trajectories: (N, T, D) positions [mm]; rollout n is valid for its first lengths[n] points.
      lengths: (N,) ints in [1, T].
      align: "arclength" (default) or "time" (see the module docstring).
    Returns:
      (N, n_samples, D).
    """
    tr = np.asarray(trajectories, np.float64)
    lengths = np.asarray(lengths).astype(int).ravel()
    if tr.ndim != 3 or lengths.shape[0] != tr.shape[0]:
        raise ValueError(f"trajectories must be (N, T, D) with N lengths; got {tr.shape} and {lengths.shape}")
    if np.any(lengths < 1) or np.any(lengths > tr.shape[1]):
        raise ValueError(f"lengths must lie in [1, {tr.shape[1]}], got {lengths}")
    return np.stack([_resample_one(tr[i, : lengths[i]], n_samples, align) for i in range(tr.shape[0])])


def spread_about_mean(aligned) -> dict:
    """Per-axis RMS deviation from the mean trajectory of aligned rollouts (N, K, D) [mm].

    Returns {"sigma": (D,) array, "mean_trajectory": (K, D)}.
    """
    a = np.asarray(aligned, np.float64)
    mean = a.mean(axis=0)
    sigma = np.sqrt(np.mean((a - mean[None]) ** 2, axis=(0, 1)))
    return {"sigma": sigma, "mean_trajectory": mean}


def pca_stds(points) -> tuple[np.ndarray, np.ndarray]:
    """Principal standard deviations (descending, ddof = 0) and axes (columns) of a (M, D) cloud [mm]."""
    p = np.asarray(points, np.float64)
    c = p - p.mean(axis=0, keepdims=True)
    cov = c.T @ c / max(p.shape[0], 1)
    w, v = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    return np.sqrt(np.maximum(w[order], 0.0)), v[:, order]


def _lateral_width(aligned: np.ndarray, dims: Sequence[int]) -> float:
    a = aligned[..., list(dims)]
    mean = a.mean(axis=0)
    _, axes = pca_stds(mean)
    main = axes[:, 0]
    r = a - mean[None]
    perp = r - (r @ main)[..., None] * main
    return float(np.sqrt(np.mean(np.sum(perp**2, axis=-1))))


def lateral_widths(aligned) -> dict:
    """{"xy", "xz", "3d"} lateral widths [mm] of aligned rollouts (N, K, 3) (see the module docstring)."""
    a = np.asarray(aligned, np.float64)
    if a.shape[-1] != 3:
        raise ValueError(f"lateral_widths needs 3D points, got {a.shape}")
    out = {name: _lateral_width(a, dims) for name, dims in PLANES.items()}
    out["3d"] = _lateral_width(a, (0, 1, 2))
    return out


def visitation_stats(points) -> dict:
    """Paper-style spread of a pooled (M, 3) cloud of tip positions [mm].

    Returns {"sigma": (3,) per-axis std, "pca_xy", "pca_xz", "pca_3d": principal stds
    (descending), "width_xy", "width_xz": minor principal std of the plane,
    "width_3d": sqrt(s2^2 + s3^2) (everything across the main axis)}.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    out = {"sigma": p.std(axis=0)}
    for name, dims in PLANES.items():
        s, _ = pca_stds(p[:, list(dims)])
        out[f"pca_{name}"] = s
        out[f"width_{name}"] = float(s[-1])
    s, _ = pca_stds(p)
    out["pca_3d"] = s
    out["width_3d"] = float(np.sqrt(s[1] ** 2 + s[2] ** 2))
    return out


def trajectory_consistency(trajectories, lengths, n_samples: int = 100, align: str = "arclength") -> dict:
    """All consistency metrics of N rollouts (N, T, 3) with valid lengths (N,), as plain floats [mm].

    Keys: sigma_x, sigma_y, sigma_z (about the mean trajectory), sigma_w_xy, sigma_w_xz, sigma_w_3d
    (lateral widths), and visit_sigma_{x,y,z}, visit_w_{xy,xz,3d} (pooled visitation, paper style),
    plus "align" and "n_samples".
    """
    tr = np.asarray(trajectories, np.float64)
    lengths = np.asarray(lengths).astype(int)
    aligned = align_trajectories(tr, lengths, n_samples, align)
    spread = spread_about_mean(aligned)
    widths = lateral_widths(aligned)
    pooled = np.concatenate([tr[i, : lengths[i]] for i in range(tr.shape[0])], axis=0)
    visit = visitation_stats(pooled)
    out = {"align": align, "n_samples": int(n_samples), "n_rollouts": int(tr.shape[0])}
    for i, ax in enumerate(AXES):
        out[f"sigma_{ax}"] = float(spread["sigma"][i])
        out[f"visit_sigma_{ax}"] = float(visit["sigma"][i])
    for name in ("xy", "xz", "3d"):
        out[f"sigma_w_{name}"] = widths[name]
        out[f"visit_w_{name}"] = visit[f"width_{name}"]
    return out
