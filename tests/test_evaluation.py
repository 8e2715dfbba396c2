"""endojax.evaluation: the batched jitted rollout against a step-by-step reference, lanes, padding.

Uses the quick experiment preset's env, network sizes, NMPC and block, so the compiled rollout is
the one tests/test_experiments_quick.py runs too (one env and evaluator for both: tests/conftest.py).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax import evaluation as E
from endojax.agents.networks import ActorCriticNetworks


@pytest.fixture(scope="module")
def setup(quick_experiments):
    preset, env = quick_experiments.preset, quick_experiments.env
    net = preset.train.network_config(env.observation_size, env.action_size)
    p = ActorCriticNetworks(net).init(jax.random.PRNGKey(3))
    d = env.observation_size
    params = {"embedder": p["embedder"], "policy": p["policy"],
              "obs_norm": {"mean": np.zeros(d, np.float32), "std": np.ones(d, np.float32)}}
    spec = E.PolicySpec(net, normalize=False)
    ncfg = E.nmpc_config_for_env(env, **dict(preset.nmpc_kw))
    ev = quick_experiments.make_evaluator(env, spec, ncfg, block=preset.block, record=True)
    k_lcca = E.keys_for_target(env, "lcca", 2, 0)
    k_bct = E.keys_for_target(env, "bct", 1, 0)
    pk = np.asarray(jax.random.split(jax.random.PRNGKey(9), 3))
    a = k_lcca[0]
    reset = np.stack([a, a, a, a, a, a, a, k_lcca[1], k_bct[0]])
    pkeys = np.stack([pk[0], pk[0], pk[0], pk[1], pk[0], pk[0], pk[0], pk[0], pk[0]])
    lanes = E.make_lanes(reset, pkeys,
                         stochastic=[False, False, True, True, True, False, False, False, False],
                         refine_on=[False, False, False, False, False, True, True, False, False],
                         lambda_mpc=[0, 0, 0, 0, 0, 0.1, 1.0, 0, 0])
    res = ev.run(params, lanes)
    return env, spec, params, ev, lanes, res, net


def test_keys_for_target(setup):
    env, *_ = setup
    names = env.config.targets
    for t in ("bct", "lsa"):
        keys = E.keys_for_target(env, t, 5, 1)
        assert keys.shape == (5, 2) and len({tuple(k) for k in keys}) == 5
        idx = jax.vmap(lambda k: E._target_index_of_key(k, len(names)))(jnp.asarray(keys))
        assert all(names[int(i)] == t for i in idx)
    with pytest.raises(ValueError, match="not one of"):
        E.keys_for_target(env, "rsa", 1, 0)


def test_lanes_shapes_and_bookkeeping(setup):
    env, _, _, ev, lanes, res, _ = setup
    b, t = lanes.size, env.config.max_steps
    assert b < ev.block  # the lanes were padded to a block, and the padding is dropped
    assert res["tip_mm"].shape == (b, t + 1, 3) and res["tip_xy"].shape == (b, t + 1, 2)
    assert res["u_rl"].shape == (b, t, 2) and res["u_exec"].shape == (b, t, 2)
    assert all(np.shape(v)[0] == b for v in res.values())
    names = env.config.targets
    tid = {n: int(i) for n, i in zip(names, np.asarray(env.target_ids))}
    np.testing.assert_array_equal(res["target"], [tid["lcca"]] * 8 + [tid["bct"]])
    np.testing.assert_array_equal(res["traj_len"], res["length"] + 1)
    assert np.all(res["length"] >= 1) and np.all(res["length"] <= t)
    np.testing.assert_array_equal(res["steps"], res["length"])  # every episode ended (truncation at t)
    assert not res["unfinished"].any()
    # The return the rollout accumulates is the env's own episode return.
    np.testing.assert_allclose(res["return_accumulated"], res["return"], rtol=1e-5, atol=1e-6)
    # A finished episode is frozen: its last valid point repeats.
    for i in range(b):
        n = res["traj_len"][i]
        np.testing.assert_array_equal(res["tip_mm"][i, n:], np.broadcast_to(res["tip_mm"][i, n - 1], (t + 1 - n, 3)))
    assert np.all(res["near_wall_steps"] <= res["length"])
    assert np.all(np.isfinite(res["clearance_min_mm"]))


def test_lane_semantics(setup):
    env, _, _, _, _, res, _ = setup
    tip = res["tip_mm"]
    np.testing.assert_array_equal(tip[:7, 0], np.broadcast_to(tip[0, 0], (7, 3)))  # one reset key: one start
    np.testing.assert_array_equal(tip[0], tip[1])  # deterministic: identical
    np.testing.assert_array_equal(tip[2], tip[4])  # same sampling key: identical
    assert np.abs(tip[2] - tip[3]).max() > 1e-3  # other sampling key: another rollout
    assert np.abs(tip[0] - tip[2]).max() > 1e-3  # sampling differs from the mean action
    assert np.all(res["intervention_norm_mean"][:5] == 0.0) and np.all(res["intervention_norm_mean"][7:] == 0.0)
    assert np.all(res["intervention_norm_mean"][5:7] > 0.0)  # refined lanes change the intent
    # ... differently at lambda 0.1 and 1 (compared on the intervention: an episode may end in a
    # simulation failure on its first step and then never move)
    assert res["intervention_norm_mean"][5] != res["intervention_norm_mean"][6]
    # The per-step intent and executed command: equal where unrefined; where refined, their mean difference over
    # the episode's steps is the reported intervention, and both stay within the actuator limits.
    unrefined = [i for i in range(len(tip)) if i not in (5, 6)]
    np.testing.assert_array_equal(res["u_exec"][unrefined], res["u_rl"][unrefined])
    limits = np.asarray(env.action_limits)
    for i in (5, 6):
        n = int(res["length"][i])
        dv = np.abs(res["u_exec"][i, :n] - res["u_rl"][i, :n]).mean(0)
        np.testing.assert_allclose(dv, [res["intervention_v_mm_s_mean"][i], res["intervention_omega_rad_s_mean"][i]],
                                   rtol=1e-4, atol=1e-4)
    assert np.all(np.abs(res["u_rl"]) <= limits * (1 + 1e-6)) and np.all(np.abs(res["u_exec"]) <= limits * (1 + 1e-6))


def test_rollout_matches_step_by_step_reference(setup):
    """Lane 0 (deterministic, unrefined) against a Python loop over the jitted single env step."""
    env, spec, params, _, lanes, res, net = setup
    networks = ActorCriticNetworks(net)
    step = jax.jit(env.step)
    act = jax.jit(lambda c, o: networks.embed_step(params["embedder"], c, o[None], jnp.zeros((1,))))
    st = jax.jit(env.reset)(jnp.asarray(lanes.reset_key[0]))
    carry = networks.initial_carry((1,))
    tips, intents, ret = [np.asarray(st.info["tip_mm"])], [], 0.0
    for _ in range(env.config.max_steps):
        carry, z = act(carry, st.obs)
        a = networks.deterministic_action(params["policy"], z)[0]
        intents.append(np.asarray(a) * np.asarray(env.action_limits))
        st = step(st, a)
        tips.append(np.asarray(st.info["tip_mm"]))
        ret += float(st.reward)
        if float(st.done) > 0.5:
            break
    n = len(tips)
    assert res["traj_len"][0] == n
    np.testing.assert_allclose(res["tip_mm"][0, :n], np.stack(tips), atol=1e-3)
    np.testing.assert_allclose(res["u_rl"][0, :n - 1], np.stack(intents), rtol=1e-5, atol=1e-4)
    assert res["return"][0] == pytest.approx(ret, abs=1e-4)
    assert res["path_ratio"][0] == pytest.approx(float(st.metrics["path_ratio"]), abs=1e-5)


def test_summarize(setup):
    _, _, _, _, _, res, _ = setup
    s = E.summarize(res, slice(0, 5))
    assert s["success"]["n"] == 5
    assert s["intervention_norm"]["mean"] == 0.0
    assert 0.0 <= s["near_wall_step_fraction"] <= 1.0
    for k in ("path_ratio", "return", "wall_force_mean_un", "clearance_min_mm"):
        assert np.isfinite(s[k]["mean"])


def test_command_line_overrides_reach_the_preset_and_the_trainer(monkeypatch, tmp_path):
    """--block changes the preset the scripts get; --total-env-steps the config they train with."""
    import argparse

    ap = argparse.ArgumentParser()
    E.add_common_args(ap)
    args = ap.parse_args(["--quick", "--no-cache", "--block", "5", "--total-env-steps", "96",
                          "--run-root", str(tmp_path)])
    monkeypatch.setattr(E, "experiment_env", lambda preset, tree=None: "env")
    preset, env = E.setup(args)
    assert preset.block == 5 and env == "env"
    assert E.experiment_preset(True).block != 5  # the shared preset is untouched

    seen = {}

    def fake_train(env, config, run_dir, **kw):
        seen["config"], seen["run_dir"] = config, run_dir
        return {"finished": False, "env_steps": 64, "checkpoint": None, "wall_clock_s": 0.0, "summary": None}

    monkeypatch.setattr(E, "train_with_budget", fake_train)
    pol, info = E.provide_policy("ddpg", args, preset, env)
    assert pol is None and not info["finished"]
    assert seen["config"].total_env_steps == 96 and info["total_env_steps"] == 96
    assert seen["config"].algorithm == "ddpg" and seen["run_dir"] == tmp_path / "ddpg"
    # Without the flag: the preset's length.
    args = ap.parse_args(["--quick", "--no-cache", "--run-root", str(tmp_path)])
    E.provide_policy("sac", args, preset, env)
    assert seen["config"].total_env_steps == preset.train.total_env_steps != 96


def test_per_target_training_of_chosen_targets(monkeypatch, tmp_path, experiment_script):
    """compare_anatomies --train-only --per-target --train-targets lcca trains only the LCCA member
    (`provide_policy(targets=)`), and the flag is refused where the comparison needs every target."""
    seen = {}

    def fake_train(env, config, run_dir, targets, **kw):
        seen["targets"], seen["run_dir"] = tuple(targets), run_dir
        return {t: {"finished": False, "env_steps": 64, "checkpoint": None, "wall_clock_s": 0.0, "summary": None}
                for t in targets}

    monkeypatch.setattr(E, "train_targets_with_budget", fake_train)
    monkeypatch.setattr(E, "experiment_env", lambda preset, tree=None: "env")
    script = experiment_script("compare_anatomies")
    base = ["--quick", "--no-cache", "--run-root", str(tmp_path), "--train-only", "--per-target", "--algo", "sac"]
    prov = script.main(base + ["--train-targets", "LCCA"])
    assert seen["targets"] == ("lcca",) and seen["run_dir"] == tmp_path / "sac"
    assert not prov["sac"]["finished"] and set(prov["sac"]["checkpoint"]) == {"lcca"}
    script.main(base)
    assert seen["targets"] == E.TARGETS
    not_train_only = [a for a in base if a != "--train-only"]
    for bad in (not_train_only + ["--train-targets", "lcca"], base + ["--train-targets", "rca"],
                base + ["--train-targets", ","]):
        with pytest.raises(SystemExit):
            script.main(bad)


def test_env_overrides_from_the_command_line(monkeypatch):
    """--env-set KEY=VALUE replaces or joins the preset's make_env keywords (the env the scripts build and
    record); an unknown key stops the script with the known ones listed."""
    import argparse

    ap = argparse.ArgumentParser()
    E.add_common_args(ap)
    made = {}
    monkeypatch.setattr(E, "experiment_env", lambda preset, tree=None: made.setdefault("kw", dict(preset.env_kw)))
    args = ap.parse_args(["--quick", "--no-cache", "--env-set", "action_noise_std=0.0",
                          "--env-set", "friction_range=None", "--env-set", "initial_insertion_extra_mm=10.0"])
    preset, env = E.setup(args)
    base = dict(E.experiment_preset(True).env_kw)
    assert base["action_noise_std"] == 0.05 and base["friction_range"] is not None  # what the flags replace
    assert env == dict(preset.env_kw) == {**base, "action_noise_std": 0.0, "friction_range": None,
                                           "initial_insertion_extra_mm": 10.0}
    assert dict(E.experiment_preset(True).env_kw) == base  # the shared preset is untouched
    with pytest.raises(SystemExit, match="unknown NavigationConfig / GuidewireConfig field 'noise'"):
        E.setup(ap.parse_args(["--quick", "--no-cache", "--env-set", "noise=0.0"]))
    with pytest.raises(SystemExit, match="field 'targets'"):  # fixed to E.TARGETS by experiment_env
        E.setup(ap.parse_args(["--quick", "--no-cache", "--env-set", "targets=('lcca',)"]))


def test_train_overrides_from_the_command_line(monkeypatch):
    """--train-set KEY=VALUE replaces TrainConfig fields for both algorithms; an unknown key, `algorithm`
    and `total_env_steps` (its own flag) stop the script."""
    import argparse

    ap = argparse.ArgumentParser()
    E.add_common_args(ap)
    monkeypatch.setattr(E, "experiment_env", lambda preset, tree=None: None)
    base = E.experiment_preset(False).train
    assert base.checkpoint_replay is True and base.eval_every_chunks == 2  # what the flags replace
    preset, _ = E.setup(ap.parse_args(["--no-cache", "--train-set", "checkpoint_replay=False",
                                       "--train-set", "eval_every_chunks=4"]))
    for algo in ("sac", "ddpg"):
        c = preset.train_config(algo)
        assert (c.algorithm, c.checkpoint_replay, c.eval_every_chunks) == (algo, False, 4)
        assert c.replace(checkpoint_replay=True, eval_every_chunks=2) == base.replace(algorithm=algo)
    assert E.experiment_preset(False).train == base  # the shared preset is untouched
    for bad in ("replay=False", "algorithm=ddpg", "total_env_steps=5"):
        with pytest.raises(SystemExit, match="--train-set: unknown TrainConfig field"):
            E.setup(ap.parse_args(["--no-cache", "--train-set", bad]))


def test_policy_env_differences_name_what_differs(quick_experiments, capsys):
    """A loaded policy's training env (policy.json provenance: describe_env's config and wire) against the env
    it is evaluated in: the fields that differ, printed; nothing for policies that recorded no config."""
    import json
    from pathlib import Path

    from endojax.agents.train import describe_env

    env = quick_experiments.env
    info = describe_env(env)
    assert info["config"]["max_steps"] == env.config.max_steps and info["wire"]["n_tip"] == env.wire.n_tip
    trained = json.loads(json.dumps(info))
    trained["config"]["action_noise_std"] = 0.0  # the quick preset's env has 0.05
    trained["wire"]["n_tip"] = env.wire.n_tip + 1
    pol = E.LoadedPolicy(None, {}, {"provenance": {"env": trained}}, Path("."))
    diff = E.policy_env_differences(pol, env, "sac")
    assert diff == {"config.action_noise_std": [0.0, 0.05], "wire.n_tip": [env.wire.n_tip + 1, env.wire.n_tip]}
    assert "config.action_noise_std 0.0 -> 0.05" in capsys.readouterr().out
    old = {k: v for k, v in info.items() if k not in ("config", "wire")}  # exported before the config was recorded
    assert E.policy_env_differences(E.LoadedPolicy(None, {}, {"provenance": {"env": old}}, Path(".")), env) == {}
    assert E.policy_env_differences(E.LoadedPolicy(None, {}, {"provenance": {"env": info}}, Path(".")), env) == {}


def test_nmpc_overrides_from_the_command_line():
    """--nmpc KEY=VALUE changes the experiments' NMPC on top of the preset's settings; unknown keys fail."""
    import argparse

    class FakeEnv:
        action_limits = np.array([35.0, 3.14], np.float32)
        config = type("C", (), {"control_dt_s": 0.125})()

    ap = argparse.ArgumentParser()
    E.add_common_args(ap)
    preset = E.experiment_preset(True)
    base = E.experiment_nmpc_config(FakeEnv(), preset)
    assert (base.tip_heading, base.horizon, base.v_ref_mm_s) == ("lumen", 5, 35.0)  # EXPERIMENT_REFINE_MODEL
    assert base.d_max_mm == E.D_MAX_MM and base.dt_s == 0.125
    assert (base.v_min_mm_s, base.v_max_mm_s) == (-35.0, 35.0)  # the env's limits: the refinement may retract
    args = ap.parse_args(["--quick", "--nmpc", "tip_heading=tip", "--nmpc", "horizon=20"])
    cfg = E.experiment_nmpc_config(FakeEnv(), preset, args.nmpc)
    assert (cfg.tip_heading, cfg.horizon) == ("tip", 20)
    assert (cfg.d_max_mm, cfg.q_position_per_mm2) == (base.d_max_mm, base.q_position_per_mm2)  # the rest as before
    with pytest.raises(ValueError, match="NMPCConfig field"):
        E.experiment_nmpc_config(FakeEnv(), preset, ["horizn=5"])
    with pytest.raises(ValueError, match="tip_heading"):
        E.experiment_nmpc_config(FakeEnv(), preset, ["tip_heading=knee"])
    # The full preset's reference follows the intent's speed (session 29's selection); the quick one keeps
    # the fixed reference, and either can be switched from the command line.
    full = E.experiment_preset(False)
    assert E.experiment_nmpc_config(FakeEnv(), full).v_ref_mode == "intent" and base.v_ref_mode == "fixed"
    assert E.experiment_nmpc_config(FakeEnv(), full, ["v_ref_mode=fixed"]).v_ref_mode == "fixed"
    assert full.lambda_selected in full.lambdas  # "ours" is one of the ablation's rows


def test_experiments_state_weight_scale_spreads_the_refinement_authority():
    """With NMPCConfig's Q the reference saturates the refinement from small lambda on; the experiments'
    Q x NMPC_STATE_WEIGHT_SCALE leaves lambda = 0.1 mostly to the intent and lets the authority grow with
    lambda (synthetic tip states near an arch-like path; docs/experiments.md has the env-state study)."""
    from endojax.control import kinematic, nmpc

    rng = np.random.default_rng(0)
    n = 48
    ang = np.linspace(0.0, np.pi, 32)
    path = np.stack([40.0 * np.cos(ang), 40.0 * np.sin(ang)], -1).astype(np.float32)  # mm
    a = rng.uniform(0.2, 2.6, n)
    off = rng.uniform(-10.0, 10.0, n)  # mm from the centreline
    pos = np.stack([(40.0 + off) * np.cos(a), (40.0 + off) * np.sin(a)], -1)
    heading = a + np.pi / 2 + rng.uniform(-1.5, 1.5, n)
    x0 = np.concatenate([pos, np.zeros((n, 2)), heading[:, None]], -1).astype(np.float32)
    u_rl = np.stack([rng.uniform(0.0, 35.0, n), rng.uniform(-3.14, 3.14, n)], -1).astype(np.float32)

    kw = dict(E.experiment_preset(False).nmpc_kw)
    cfg_scaled = nmpc.default_config(**kw)
    cfg = nmpc.default_config(**{k: v for k, v in kw.items() if not k.startswith("q_")})
    # The state weights reach the solve only as its (traced) cost weights: one compiled solve serves both
    # configs, which differ in nothing else (a second jit of the scaled config's solve cost ~13 s on CPU).
    assert cfg_scaled.replace(**{k: getattr(cfg, k) for k in kw if k.startswith("q_")}) == cfg != cfg_scaled

    def one(x, u, w):
        xr = kinematic.reference_trajectory(x, jnp.asarray(path), cfg.horizon, cfg.dt_s, cfg.v_ref_mm_s)
        return nmpc.solve(cfg, x, u, xr, jnp.asarray(path), None, w).u[0]

    f = jax.jit(jax.vmap(one, in_axes=(0, 0, None)))

    def shares(config):
        w0 = nmpc.cost_weights(config, jnp.float32)
        norm = {}
        for lam in (0.0, 0.1, 0.5, 1.0):
            d = np.asarray(f(x0, u_rl, w0._replace(lambda_mpc=jnp.float32(lam)))) - u_rl
            norm[lam] = float(np.mean(np.sqrt(np.sum(np.asarray(w0.r) * d * d, -1))))
        span = norm[1.0] - norm[0.0]
        assert span > 0.1, norm  # lambda = 1 ignores the intent: far from the projected intent
        return {lam: (norm[lam] - norm[0.0]) / span for lam in (0.1, 0.5)}

    scaled = shares(cfg_scaled)
    unscaled = shares(cfg)
    # Measured (H 5, v_ref 35, v_min -35 since session 15): unscaled 0.75 at lambda 0.1 (1.01 at 0.5); scaled
    # 0.05 at 0.1, 0.38 at 0.5 (H 20, v_ref 15, v_min 0 before: 0.66 (0.91); 0.16, 0.53).
    assert unscaled[0.1] > 0.5, unscaled
    assert scaled[0.1] < 0.35 and scaled[0.5] > scaled[0.1] + 0.2, scaled
