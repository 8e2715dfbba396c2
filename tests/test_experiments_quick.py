"""The three paper experiments in --quick mode: they run and write their files with the expected
keys and finite values.

One tiny SAC and one tiny DDPG policy are trained once for the module (experiments' shared run
root) and reused by every script; the scripts run in this process on one quick env, and their
rollouts share one evaluator (compiled program) per policy network, NMPC and block, with
tests/test_evaluation.py too (tests/conftest.py). The generalisation row of compare_anatomies
compiles two more programs and is left out here (--skip-generalisation);
`python experiments/compare_anatomies.py --quick` runs it, and tests/test_held_out_arches.py checks
its bank (never a training arch; the env serves the three targets) without compiling.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from endojax import evaluation as E


@pytest.fixture(scope="module")
def shared(quick_experiments):
    """The scripts' `E.setup` gives the session's quick env and `E.make_evaluator` its evaluators."""
    setup = E.setup

    def shared_setup(args):
        if not args.quick:
            return setup(args)
        if not args.no_cache:
            E.enable_compilation_cache(".jax_cache")  # as E.setup (a no-op: the session has a cache)
        return quick_experiments.preset, quick_experiments.env

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(E, "setup", shared_setup)
        mp.setattr(E, "make_evaluator", quick_experiments.make_evaluator)
        yield


@pytest.fixture(scope="module")
def run_root(tmp_path_factory, shared, experiment_script):
    root = tmp_path_factory.mktemp("exp_runs")
    prov = experiment_script("compare_anatomies").main(["--quick", "--train-only", "--run-root", str(root)])
    assert prov["sac"]["finished"] and prov["ddpg"]["finished"]
    return root


def _read(out: Path, figures):
    for f in ("results.json", "results.md", *figures):
        assert (out / f).exists() and (out / f).stat().st_size > 0, f
    return json.loads((out / "results.json").read_text())


def test_ablation_lambda_quick(run_root, tmp_path, experiment_script):
    out = tmp_path / "ablation"
    experiment_script("ablation_lambda").main(["--quick", "--run-root", str(run_root), "--out", str(out)])
    r = _read(out, ["lambda_heatmap.png"])
    preset = E.experiment_preset(True)
    assert r["lambdas"] == list(preset.lambdas)
    assert [row["row"] for row in r["rows"]][0] == "RL only" and len(r["rows"]) == 1 + len(preset.lambdas)
    for row in r["rows"]:
        assert row["success"]["n"] == preset.episodes
        for k in ("path_ratio", "return", "intervention_norm", "wall_force_mean_un", "clearance_min_mm"):
            assert math.isfinite(row[k]["mean"]), (row["row"], k)
        assert 0.0 <= row["boundary_violation_rate"] <= 1.0
    assert r["rows"][0]["intervention_norm"]["mean"] == 0.0
    assert all(row["intervention_norm"]["mean"] > 0.0 for row in r["rows"][1:])
    assert set(r["normalised_scores"]) == {"success", "return", "steps", "path_ratio"}
    assert "lambda=0.1" in (out / "results.md").read_text()


def test_trajectory_consistency_quick(run_root, tmp_path, experiment_script):
    out = tmp_path / "traj"
    experiment_script("trajectory_consistency").main(["--quick", "--run-root", str(run_root), "--out", str(out)])
    r = _read(out, ["trajectories_3d.png", "density_xy.png", "density_xz.png"])
    assert set(r["methods"]) == {"RL", "RL + NMPC"} and r["align"] == "arclength"
    for m in r["methods"].values():
        c = m["consistency"]
        for k in ("sigma_x", "sigma_y", "sigma_z", "sigma_w_xy", "sigma_w_xz", "sigma_w_3d",
                  "visit_sigma_x", "visit_w_xy"):
            assert math.isfinite(c[k]) and c[k] >= 0.0, k
        assert c["n_rollouts"] == r["rollouts"]
    # The rollouts differ (policy sampling), so the plain policy has a spread.
    assert r["methods"]["RL"]["consistency"]["sigma_w_3d"] > 0.0
    assert set(r["reduction"]) >= {"sigma_x", "sigma_w_xy"}


@pytest.fixture(scope="module")
def compare_out(run_root, tmp_path_factory, experiment_script):
    """The one-policy comparison's results folder (two tests read it)."""
    out = tmp_path_factory.mktemp("compare")
    experiment_script("compare_anatomies").main(["--quick", "--run-root", str(run_root), "--out", str(out),
                                                 "--skip-generalisation"])
    return out


def test_compare_anatomies_quick(compare_out):
    r = _read(compare_out, ["comparison.png"])
    preset = E.experiment_preset(True)
    assert set(r["table"]) == set(E.TARGETS)
    for t in E.TARGETS:
        assert set(r["table"][t]) == {"SAC", "DDPG", "Ours"}
        for m, s in r["table"][t].items():
            assert s["success"]["n"] == preset.episodes
            assert math.isfinite(s["path_ratio"]["mean"]) and math.isfinite(s["return"]["mean"])
    agg = r["aggregate"]
    assert set(agg["success"]) == {"SAC", "DDPG", "Ours"}
    assert agg["success"]["Ours"]["n"] == 3 * preset.episodes
    assert set(agg["welch_steps_vs"]) == {"SAC", "DDPG"}
    for t in E.TARGETS:
        assert set(r["table_sampled"][t]) == {"SAC sampled", "Ours sampled"}
        assert all(s["success"]["n"] == preset.episodes for s in r["table_sampled"][t].values())
    # Sampling changes the actions: the sampled rows' episodes are not the deterministic ones.
    pe = r["per_episode"]
    assert any(pe["SAC sampled"][t]["return"] != pe["SAC"][t]["return"] for t in E.TARGETS)
    assert r["aggregate_sampled"]["success"]["Ours sampled"]["n"] == 3 * preset.episodes
    assert r["generalisation"] is None and r["status"] == "complete"
    assert "Welch" in (compare_out / "results.md").read_text()


def test_compare_anatomies_resumes_only_a_matching_interrupted_main_table(compare_out, tmp_path, experiment_script):
    """A results.json cut off during the generalisation row is reused only when every setting matches."""
    ca = experiment_script("compare_anatomies")
    r = json.loads((compare_out / "results.json").read_text())
    keys = ("mode", "episodes_per_target", "seed", "lambda_mpc", "policy_per_target", "policies", "nmpc_config", "env")
    run_key = {k: r[k] for k in keys}
    path = tmp_path / "results.json"
    path.write_text(json.dumps(r))
    assert ca._interrupted_main_table(path, run_key) is None  # complete: nothing to resume
    path.write_text(json.dumps({**r, "status": ca.MAIN_ONLY}))
    kept = ca._interrupted_main_table(path, run_key)
    assert kept is not None and kept["table"] == r["table"]
    other_nmpc = {**run_key, "nmpc_config": {**run_key["nmpc_config"], "v_ref_mm_s": 5.0 + run_key["nmpc_config"]["v_ref_mm_s"]}}
    assert ca._interrupted_main_table(path, other_nmpc) is None
    assert ca._interrupted_main_table(path, {**run_key, "seed": r["seed"] + 1}) is None
    path.write_text("{not json")
    assert ca._interrupted_main_table(path, run_key) is None
    assert ca._interrupted_main_table(tmp_path / "missing.json", run_key) is None


def test_compare_anatomies_per_target_policies_evaluate_each_on_its_own_target(run_root, compare_out, tmp_path,
                                                                              experiment_script):
    """--per-target evaluates target t with the policy in <checkpoint>/<t>: given the shared policy in
    every target's folder it must reproduce the one-policy run's episodes (same keys, same program)."""
    joint = compare_out
    folders = {}
    for algo in ("sac", "ddpg"):
        folders[algo] = tmp_path / f"{algo}_per_target"
        for t in E.TARGETS:  # (as the device scripts ship them: a run folder with its policy/ export only)
            (folders[algo] / t).mkdir(parents=True)
            (folders[algo] / t / "policy").symlink_to(run_root / algo / "policy")
    out = tmp_path / "per_target"
    experiment_script("compare_anatomies").main(["--quick", "--per-target", "--checkpoint", str(folders["sac"]),
                                                 "--checkpoint-ddpg", str(folders["ddpg"]), "--out", str(out),
                                                 "--skip-generalisation"])
    a, b = (json.loads((d / "results.json").read_text()) for d in (joint, out))
    assert b["policy_per_target"] and not a["policy_per_target"]
    assert set(b["policies"]["sac"]["policy_folder"]) == set(E.TARGETS)
    for name in ("SAC", "DDPG", "Ours", "SAC sampled", "Ours sampled"):
        for t in E.TARGETS:
            ea, eb = a["per_episode"][name][t], b["per_episode"][name][t]
            assert ea["success"] == eb["success"] and ea["steps"] == eb["steps"], (name, t)
            np.testing.assert_allclose(eb["return"], ea["return"], rtol=1e-5, atol=1e-6)
    assert "one per target" in (out / "results.md").read_text()


def test_per_target_checkpoints_of_different_networks_are_refused(run_root, tmp_path):
    """One compiled rollout serves every target, so their policies must share network and normalisation."""
    import argparse

    folder = tmp_path / "mixed"
    for t, algo in zip(E.TARGETS, ("sac", "ddpg", "sac")):
        (folder / t).mkdir(parents=True)
        (folder / t / "policy").symlink_to(run_root / algo / "policy")
    args = argparse.Namespace(per_target=True)
    with pytest.raises(ValueError, match="differ in network"):
        E.provide_policy("sac", args, E.experiment_preset(True), None, str(folder))


def test_a_one_target_study_loads_only_that_targets_policy(run_root, tmp_path, quick_experiments):
    """`targets=` (the ablation's and the trajectory study's --target) reads only those folders, so a device
    call need not carry the other targets' policies; all targets are still required by default."""
    import argparse

    folder = tmp_path / "only_lsa"
    (folder / "lsa").mkdir(parents=True)
    (folder / "lsa" / "policy").symlink_to(run_root / "sac" / "policy")
    args = argparse.Namespace(per_target=True)
    pols, prov = E.provide_policy("sac", args, E.experiment_preset(True), quick_experiments.env, str(folder),
                                  targets=("lsa",))
    assert set(pols) == {"lsa"} and set(prov["policy_folder"]) == {"lsa"}
    with pytest.raises(FileNotFoundError, match="bct"):
        E.provide_policy("sac", args, E.experiment_preset(True), quick_experiments.env, str(folder))
    with pytest.raises(ValueError, match="unknown targets"):
        E.provide_policy("sac", args, E.experiment_preset(True), quick_experiments.env, str(folder), targets=("rca",))


def test_a_kept_best_policy_is_the_one_evaluated(run_root, tmp_path, quick_experiments):
    """A run folder with `best_policy/` (TrainConfig.keep_best: its best deterministic evaluation) is evaluated
    with that policy, a folder without one with its final policy, and the provenance says which."""
    import argparse

    folder = tmp_path / "with_best"
    chosen = {"env_steps": 123, "success_rate": 0.5, "return_mean": 1.0}
    for t in E.TARGETS:
        (folder / t).mkdir(parents=True)
        (folder / t / "policy").symlink_to(run_root / "sac" / "policy")
        if t != "lsa":
            (folder / t / "best_policy").mkdir()
            for f in ("policy.json", "params.msgpack"):
                (folder / t / "best_policy" / f).symlink_to(run_root / "sac" / "policy" / f)
            (folder / t / "best_policy" / "best.json").write_text(json.dumps({**chosen, "obs_norm_state": {}}))
    args = argparse.Namespace(per_target=True)
    pols, prov = E.provide_policy("sac", args, E.experiment_preset(True), quick_experiments.env, str(folder))
    assert pols["bct"].folder == folder / "bct" / "best_policy" and pols["lsa"].folder == folder / "lsa" / "policy"
    assert prov["selected"]["bct"] == {"selected": "best_policy", **chosen}
    assert prov["selected"]["lsa"] == {"selected": "final"}
