"""Batched, jitted evaluation rollouts of a policy (optionally NMPC-refined) on a NavigationEnv.

One call of the compiled program runs a block of `B` independent episodes ("lanes") from
fixed reset keys for up to `max_steps` control steps in one jitted loop (nothing returns to
Python per step; `early_exit.scan_until_done`: it stops once all the block's episodes have ended).
Each lane has its own

    reset_key (2,) uint32   the env.reset key: anatomy, target and randomisation of the episode
    policy_key (2,) uint32  the policy-sampling stream (used only where stochastic)
    stochastic ()  bool     sample the Gaussian policy (tanh(mean + std * eps)) instead of tanh(mean)
    refine ()      bool     execute the NMPC-refined intent (endojax.control.refine) instead of u_RL
    lambda_mpc ()  float    the refinement weight of that lane's NMPC

so one program serves the lambda ablation (lanes = lambdas x episodes), the trajectory study
(lanes = methods x rollouts from one start) and the anatomy comparison (lanes = targets x
methods x episodes). `Evaluator.run` pads the lanes to a whole number of blocks, so every
experiment with the same env, policy network and block size reuses one compiled program.

Finished episodes are frozen (their state and statistics stop changing), as in the trainer's
evaluation; per-episode metrics are the env's metrics on the step the episode ended
(success, path ratio, wall force, ...). Added here, over the steps each episode ran:
intervention of the refinement (R-norm and per component, mm/s and rad/s), the NMPC's
predicted distance-to-centreline violation (mm), and the tip's wall clearance (mm; from the
env's lumen SDF) with the number of steps closer than `d_min_mm` to the wall.

Intents in physical units: u_RL = a * env.action_limits ([mm/s, rad/s]); the executed refined
action is u_exec / env.action_limits (clipped to [-1, 1], so the env applies u_exec).

The module also holds the experiments' plumbing: loading a policy's parameters from a policy
folder, checkpoint or run folder (`load_policy_params`), reset keys that give a chosen target
(`keys_for_target`), time-boxed resumable training (`train_with_budget`) and result folders.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from endojax.agents.networks import ActorCriticNetworks, NetworkConfig, squashed_gaussian
from endojax.compilation import env_functions
from endojax.control import nmpc
from endojax.control.refine import RefineCarry, init_carry, refine
from endojax.early_exit import scan_until_done
from endojax.env.navigation import MILD_RANDOMISATION
from endojax.overrides import field_names, parse_overrides


# ----------------------------------------------------------------------------- policies
@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """The static part of a policy (hashable): network structure and observation normalisation."""

    network_config: NetworkConfig
    normalize: bool
    clip: float = 10.0
    algorithm: str = "sac"

    @property
    def gaussian(self) -> bool:
        return self.network_config.policy_kind == "gaussian"


class LoadedPolicy(NamedTuple):
    spec: PolicySpec
    params: dict  # {"embedder", "policy", "obs_norm": {"mean", "std"}} (numpy leaves)
    meta: dict  # policy.json
    folder: Path


def load_policy_params(source: str | Path, export_dir: Optional[str | Path] = None) -> LoadedPolicy:
    """Parameters of a policy folder (export_policy), a checkpoint folder or a run folder.

    A run folder without checkpoints is read from its `policy/` export. A checkpoint or run folder is
    otherwise first exported (to `export_dir`, default a temporary folder)
    with `endojax.agents.policy.export_policy`; the folder is then validated by `load_policy`
    (checksums, versions, shapes) and its params.msgpack read.
    """
    import flax.serialization

    from endojax.agents.checkpoint import latest_checkpoint
    from endojax.agents.policy import export_policy, load_policy

    src = Path(source)
    shipped = (src / "policy" / "policy.json").exists() and latest_checkpoint(src) is None
    if shipped and not (src / "policy.json").exists():
        src = src / "policy"  # a run folder shipped without its checkpoints (as the device scripts send it back)
    if not (src / "policy.json").exists():
        out = Path(export_dir) if export_dir is not None else Path(tempfile.mkdtemp(prefix="endojax-policy-"))
        src = export_policy(src, out)
    pol = load_policy(src)
    raw = flax.serialization.msgpack_restore((src / "params.msgpack").read_bytes())
    norm = pol.meta["observation_normalization"]
    spec = PolicySpec(pol.network_config, bool(norm["enabled"]), float(norm.get("clip", 10.0)),
                      pol.meta.get("algorithm", "sac"))
    return LoadedPolicy(spec, raw, pol.meta, src)


# ----------------------------------------------------------------------------- lanes
class Lanes(NamedTuple):
    """Per-episode settings, leading axis B (see the module docstring)."""

    reset_key: Any
    policy_key: Any
    stochastic: Any
    refine: Any
    lambda_mpc: Any

    @property
    def size(self) -> int:
        return int(np.shape(self.reset_key)[0])


def make_lanes(reset_keys, policy_keys=None, stochastic=False, refine_on=False, lambda_mpc=0.0) -> Lanes:
    """Lanes from (B, 2) reset keys; scalars broadcast. policy_keys default: fold_in(reset_key, 1)."""
    reset_keys = np.asarray(reset_keys, np.uint32).reshape(-1, 2)
    b = reset_keys.shape[0]
    if policy_keys is None:
        policy_keys = np.asarray(jax.vmap(lambda k: jax.random.fold_in(k, 1))(jnp.asarray(reset_keys)))
    return Lanes(reset_keys, np.asarray(policy_keys, np.uint32).reshape(b, 2),
                 np.broadcast_to(np.asarray(stochastic, bool), (b,)).copy(),
                 np.broadcast_to(np.asarray(refine_on, bool), (b,)).copy(),
                 np.broadcast_to(np.asarray(lambda_mpc, np.float32), (b,)).copy())


def concat_lanes(*parts: Lanes) -> Lanes:
    return Lanes(*(np.concatenate([getattr(p, f) for p in parts]) for f in Lanes._fields))


def _target_index_of_key(key: jax.Array, n_targets: int) -> jax.Array:
    # Mirrors NavigationEnv.reset: k_anat, k_tgt, ... = split(rng, 5); randint(k_tgt, (), 0, n).
    # The rollout records the target each episode really got, and `Evaluator.run` checks it,
    # so a change in the env's key use fails loudly instead of mislabelling episodes.
    k_tgt = jax.random.split(key, 5)[1]
    return jax.random.randint(k_tgt, (), 0, n_targets)


def keys_for_target(env, target: str, n: int, seed: int) -> np.ndarray:
    """(n, 2) reset keys fold_in(PRNGKey(seed), i), i = 0, 1, ..., kept when the env draws `target`."""
    names = tuple(env.config.targets)
    if target not in names:
        raise ValueError(f"keys_for_target: {target!r} is not one of the env's targets {names}")
    want = names.index(target)
    base = jax.random.PRNGKey(seed)
    found, start = [], 0
    while len(found) < n:
        idx = jnp.arange(start, start + 4 * n * len(names) + 16)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(idx)
        tgt = np.asarray(jax.vmap(lambda k: _target_index_of_key(k, len(names)))(keys))
        found.extend(np.asarray(keys)[tgt == want].tolist())
        start = int(idx[-1]) + 1
    return np.asarray(found[:n], np.uint32)


# ----------------------------------------------------------------------------- NMPC
def nmpc_config_for_env(env, **overrides) -> nmpc.NMPCConfig:
    """The default NMPC with the env's actuator limits and control period (dt = 1 / control_hz)."""
    v, w = (float(x) for x in np.asarray(env.action_limits))
    kw = dict(v_min_mm_s=-v, v_max_mm_s=v, omega_min_rad_s=-w, omega_max_rad_s=w, dt_s=env.config.control_dt_s)
    kw.update(overrides)
    return nmpc.default_config(**kw)


# ----------------------------------------------------------------------------- rollout
# Per-step records of a record=True evaluator (Evaluator.run): left out of the scripts' per-episode JSON.
TRAJECTORY_KEYS = ("tip_mm", "tip_xy", "u_rl", "u_exec")
EPISODE_EXTRAS = ("return_accumulated", "length", "target", "anatomy", "intervention_norm_mean", "intervention_v_mm_s_mean",
                  "intervention_omega_rad_s_mean", "nmpc_d_violation_max_mm", "clearance_min_mm",
                  "near_wall_steps")


@dataclasses.dataclass
class Evaluator:
    """A compiled evaluation program for one (env, policy structure, NMPC config, block, max_steps).

    run(params, lanes) -> dict of numpy arrays, leading axis = lanes.size:
      every env metric at the episode's end (success, failure, steps, path_ratio, return,
      wall_force_mean_un, wall_force_max_un, penetration_max_mm, inserted_mm, boundary_violation),
      and EPISODE_EXTRAS; with record=True also "tip_mm" (B, max_steps + 1, 3) and "tip_xy"
      (B, max_steps + 1, 2) (image plane) and "traj_len" (B,) = 1 + length (valid points), and per
      step the policy's intent "u_rl" and the executed command "u_exec" (B, max_steps, 2) in mm/s,
      rad/s (equal on unrefined lanes; valid for the first `length` steps).
    """

    env: Any
    spec: PolicySpec
    nmpc_config: Optional[nmpc.NMPCConfig]
    block: int
    max_steps: int
    record: bool
    _program: Any = None
    compile_s: float = 0.0
    run_s: float = 0.0

    def __post_init__(self):
        self._program = jax.jit(_build_program(self.env, self.spec, self.nmpc_config, self.block,
                                               self.max_steps, self.record))

    def run(self, params: dict, lanes: Lanes) -> dict:
        b = lanes.size
        n_blocks = max(1, math.ceil(b / self.block))
        pad = n_blocks * self.block - b
        # Padding lanes repeat the first lane; their results are dropped.
        padded = Lanes(*(np.concatenate([f, np.repeat(f[:1], pad, axis=0)]) if pad else f for f in lanes))
        params = jax.tree.map(jnp.asarray, params)
        outs = []
        for i in range(n_blocks):
            sl = slice(i * self.block, (i + 1) * self.block)
            block = Lanes(*(jnp.asarray(f[sl]) for f in padded))
            t0 = time.perf_counter()
            out = jax.device_get(self._program(params, block))
            dt = time.perf_counter() - t0
            if i == 0 and self.compile_s == 0.0:
                self.compile_s = dt  # first call: compile + run
            else:
                self.run_s += dt
            outs.append(out)
        res = {k: np.concatenate([o[k] for o in outs])[:b] for k in outs[0]}
        want = np.asarray(jax.vmap(lambda k: _target_index_of_key(k, len(self.env.config.targets)))(
            jnp.asarray(lanes.reset_key)))
        got = np.asarray(self.env.target_ids)[want]
        if not np.array_equal(got, res["target"]):
            raise RuntimeError("Evaluator: the env drew other targets than keys_for_target predicted; "
                               "NavigationEnv.reset changed its key use (update _target_index_of_key).")
        return res


def _build_program(env, spec: PolicySpec, ncfg: Optional[nmpc.NMPCConfig], block: int, max_steps: int,
                   record: bool):
    networks = ActorCriticNetworks(spec.network_config)
    limits = jnp.asarray(env.action_limits, jnp.float32)
    env_reset, env_step = env_functions(env)  # (one trace of each, shared with the trainer's)
    metric_names = sorted(jax.eval_shape(env_reset, jax.random.PRNGKey(0)).metrics)
    v_reset, v_step = jax.vmap(env_reset), jax.vmap(env_step)
    d_min = float(env.config.d_min_mm)
    B = block

    def clearance(info):
        def one(idx, p):
            return -env.sdf_fn(env.anatomy(idx))(p)

        return jax.vmap(one)(info["anatomy"], info["tip_mm"])

    def policy_action(params, lstm, obs, keys, stochastic, t):
        if spec.normalize:
            n = params["obs_norm"]
            obs = jnp.clip((obs - n["mean"]) / n["std"], -spec.clip, spec.clip)
        lstm, z = networks.embed_step(params["embedder"], lstm, obs, jnp.zeros((B,), jnp.float32))
        a_det = networks.deterministic_action(params["policy"], z)
        if not spec.gaussian:
            return lstm, a_det  # DDPG: the actor is deterministic
        mean, log_std = networks.policy_outputs(params["policy"], z)
        eps = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, t), (spec.network_config.action_size,)))(keys)
        a_sto, _ = squashed_gaussian(mean, log_std, eps)
        return lstm, jnp.where(stochastic[:, None], a_sto, a_det)

    if ncfg is not None:
        base_w = nmpc.cost_weights(ncfg, jnp.float32)

        def refine_one(u_rl, warm, tip_state, path_xy, lam):
            # One lane's refined step with its own lambda (refine closes over the weights, so the
            # per-lane lambda needs a vmap over lanes around it).
            w = base_w._replace(lambda_mpc=lam.astype(jnp.float32))
            act = refine(lambda obs, c: (u_rl, c), ncfg, w)
            u_exec, carry, info = act(jnp.zeros((1,)), RefineCarry((), warm), tip_state, path_xy)
            return u_exec, carry.warm, info

        v_refine = jax.vmap(refine_one)

    def program(params, lanes: Lanes):
        st = v_reset(lanes.reset_key)
        lstm = networks.initial_carry((B,))
        warm = init_carry((), ncfg, (B,), jnp.float32).warm if ncfg is not None else ()
        z = jnp.zeros((B,), jnp.float32)
        acc = {
            "return": z, "length": jnp.zeros((B,), jnp.int32), "intervention_norm_sum": z,
            "intervention_v_sum": z, "intervention_omega_sum": z, "nmpc_d_violation_max_mm": z,
            "clearance_min_mm": clearance(st.info), "near_wall_steps": jnp.zeros((B,), jnp.int32),
            **{m: jnp.zeros((B,), jnp.float32) for m in metric_names},
        }

        def step(carry, t):
            st, lstm, warm, active, acc = carry
            lstm, a = policy_action(params, lstm, st.obs, lanes.policy_key, lanes.stochastic, t)
            a_exec = a
            interv = jnp.zeros((B,)), jnp.zeros((B,)), jnp.zeros((B,)), jnp.zeros((B,))
            if ncfg is not None:
                u_rl = a * limits
                u_exec, warm, info = v_refine(u_rl, warm, st.info["tip_state"], st.info["path_xy"], lanes.lambda_mpc)
                on = lanes.refine
                a_exec = jnp.where(on[:, None], jnp.clip(u_exec / limits, -1.0, 1.0), a)
                interv = (jnp.where(on, info.intervention_norm, 0.0), jnp.where(on, info.intervention[:, 0], 0.0),
                          jnp.where(on, info.intervention[:, 1], 0.0), jnp.where(on, info.d_violation_mm, 0.0))
            ns = v_step(st, a_exec)
            done = ns.done > 0.5
            ending = active & done
            f = active.astype(jnp.float32)
            cl = clearance(ns.info)
            acc = {
                "return": acc["return"] + f * ns.reward,
                "length": jnp.where(active, t + 1, acc["length"]),
                "intervention_norm_sum": acc["intervention_norm_sum"] + f * interv[0],
                "intervention_v_sum": acc["intervention_v_sum"] + f * interv[1],
                "intervention_omega_sum": acc["intervention_omega_sum"] + f * interv[2],
                "nmpc_d_violation_max_mm": jnp.maximum(acc["nmpc_d_violation_max_mm"], f * interv[3]),
                "clearance_min_mm": jnp.where(active, jnp.minimum(acc["clearance_min_mm"], cl), acc["clearance_min_mm"]),
                "near_wall_steps": acc["near_wall_steps"] + (active & (cl < d_min)).astype(jnp.int32),
                **{m: jnp.where(ending, ns.metrics[m], acc[m]) for m in metric_names},
            }
            # Finished episodes stay frozen (their last state keeps being reported).
            def keep(new, old):
                c = jnp.reshape(active, active.shape + (1,) * (new.ndim - 1))
                return jnp.where(c, new, old)

            st = jax.tree.map(keep, ns, st)
            out = (st.info["tip_mm"], st.info["tip_state"][:, :2], a * limits, a_exec * limits) if record else ()
            return (st, lstm, warm, active & ~done, acc), out

        init = (st, lstm, warm, jnp.ones((B,), bool), acc)
        # stops once the block's episodes have all ended (they are frozen: the same result)
        (st_end, _, _, active, acc), traj, _ = scan_until_done(step, init, max_steps, lambda c: c[3])
        n = jnp.maximum(acc["length"], 1).astype(jnp.float32)
        out = {m: acc[m] for m in metric_names}
        out.update({
            "return_accumulated": acc["return"], "length": acc["length"], "target": st_end.info["target"],
            "anatomy": st_end.info["anatomy"], "unfinished": active,
            "intervention_norm_mean": acc["intervention_norm_sum"] / n,
            "intervention_v_mm_s_mean": acc["intervention_v_sum"] / n,
            "intervention_omega_rad_s_mean": acc["intervention_omega_sum"] / n,
            "nmpc_d_violation_max_mm": acc["nmpc_d_violation_max_mm"],
            "clearance_min_mm": acc["clearance_min_mm"], "near_wall_steps": acc["near_wall_steps"],
        })
        if record:
            tip0, xy0 = st.info["tip_mm"][None], st.info["tip_state"][None, :, :2]
            out["tip_mm"] = jnp.swapaxes(jnp.concatenate([tip0, traj[0]]), 0, 1)
            out["tip_xy"] = jnp.swapaxes(jnp.concatenate([xy0, traj[1]]), 0, 1)
            out["traj_len"] = acc["length"] + 1
            out["u_rl"], out["u_exec"] = (jnp.swapaxes(u, 0, 1) for u in traj[2:4])
        return out

    return program


def make_evaluator(env, spec: PolicySpec, nmpc_config: Optional[nmpc.NMPCConfig] = None, *, block: int = 64,
                   max_steps: Optional[int] = None, record: bool = False) -> Evaluator:
    """An `Evaluator` (compiled on its first `run`); max_steps defaults to the env's step limit."""
    steps = int(env.config.max_steps if max_steps is None else max_steps)
    return Evaluator(env, spec, nmpc_config, int(block), steps, bool(record))


# ----------------------------------------------------------------------------- summaries
def summarize(res: dict, idx=None) -> dict:
    """Table numbers of one method: success (k/n), steps of successes, path ratio, return, safety."""
    from endojax import metrics as M

    sel = (lambda a: np.asarray(a)) if idx is None else (lambda a: np.asarray(a)[idx])
    success = sel(res["success"])
    out = {"success": M.success_rate(success),
           "steps_success": M.mean_std(M.steps_of_successes(sel(res["steps"]), success)),
           "steps_all": M.mean_std(sel(res["steps"])),
           "path_ratio": M.mean_std(sel(res["path_ratio"])),
           "return": M.mean_std(sel(res["return"])),
           "failure_rate": float(np.mean(sel(res["failure"]))) if success.size else float("nan"),
           "boundary_violation_rate": float(np.mean(sel(res["boundary_violation"]))) if success.size else float("nan"),
           "near_wall_step_fraction": float(np.sum(sel(res["near_wall_steps"])) / max(np.sum(sel(res["length"])), 1)),
           "clearance_min_mm": M.mean_std(sel(res["clearance_min_mm"])),
           "wall_force_mean_un": M.mean_std(sel(res["wall_force_mean_un"])),
           "wall_force_max_un": M.mean_std(sel(res["wall_force_max_un"])),
           "intervention_norm": M.mean_std(sel(res["intervention_norm_mean"])),
           "intervention_v_mm_s": M.mean_std(sel(res["intervention_v_mm_s_mean"])),
           "intervention_omega_rad_s": M.mean_std(sel(res["intervention_omega_rad_s_mean"])),
           "nmpc_d_violation_max_mm": float(np.max(sel(res["nmpc_d_violation_max_mm"]), initial=0.0)),
           "unfinished": int(np.sum(sel(res["unfinished"])))}
    return out


# ----------------------------------------------------------------------------- plumbing
def train_with_budget(env, config, run_dir: str | Path, *, budget_s: Optional[float] = None,
                      env_name: Optional[str] = None, progress: bool = False, trainer_eval: bool = True) -> dict:
    """Train into `run_dir`, resuming from its latest checkpoint, for at most `budget_s` s in this call.

    Stops at `config.total_env_steps` or before a chunk that, taking as long as the last one, would
    end past `budget_s` of this call's wall clock (compile included; checked after each chunk,
    `agents.train.time_box_allows_next_chunk`); the final evaluation and checkpoint come after.
    trainer_eval=True runs `endojax.agents.train.train` (metrics.jsonl, TensorBoard, its own
    evaluation and summary.json); False runs only the trainer's jitted chunks and its checkpoints
    (same format, `--resume`-compatible), and the deterministic evaluation only when
    `config.eval_every_chunks` > 0 (then every that many chunks and at the end of the call, keeping
    `best_policy/` with `config.keep_best`; no random-policy evaluation, no summary): the quick CPU runs
    use it with no evaluation, the experiments' full runs with it (`_run_chunks`).
    Returns {"finished", "env_steps", "checkpoint", "wall_clock_s" (this call), "summary"} (and
    "best_policy" with trainer_eval=False).
    A run that already reached its total is not touched.
    """
    from endojax.agents import checkpoint as ckpt
    from endojax.agents.train import train

    run_dir = Path(run_dir)
    total = int(config.total_env_steps)
    latest = ckpt.latest_checkpoint(run_dir)
    offset = 0.0
    if latest is not None:
        manifest = ckpt.read_manifest(latest)
        if int(manifest["env_steps"]) >= total:
            summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else None
            return {"finished": True, "env_steps": int(manifest["env_steps"]), "checkpoint": str(latest),
                    "wall_clock_s": 0.0, "summary": summary}
        offset = float(manifest.get("wall_clock_s", 0.0))
    t0 = time.perf_counter()
    if not trainer_eval:
        return _train_chunks(env, config, run_dir, latest, offset, budget_s, env_name, t0)
    # train()'s max_wall_clock_s counts the run's whole wall clock, summed over resumptions.
    res = train(env, config, run_dir, resume=latest is not None, progress=progress, env_name=env_name,
                max_wall_clock_s=None if budget_s is None else offset + budget_s)
    latest = ckpt.latest_checkpoint(run_dir)
    steps = int(res.summary["env_steps"])
    return {"finished": steps >= total, "env_steps": steps, "checkpoint": str(latest),
            "wall_clock_s": time.perf_counter() - t0, "summary": res.summary}


def _train_chunks(env, config, run_dir: Path, latest, offset: float, budget_s, env_name, t0) -> dict:
    """The trainer's chunks and checkpoints without its evaluations (see train_with_budget)."""
    from endojax.agents import checkpoint as ckpt
    from endojax.agents.train import describe_env, make_train

    trainer = make_train(env, config)
    env_info = describe_env(env, env_name)
    state = trainer.init(jax.random.PRNGKey(config.seed))
    if latest is not None:
        state, _ = ckpt.restore_checkpoint(latest, state, config=config, env_info=env_info)
        state = trainer.place(state)

    def evaluate(s):
        return [jax.device_get(trainer.evaluate(s.agent.params, s.obs_norm, config.eval_seed))]

    return _run_chunks(trainer.chunk, state, [Path(run_dir)], [env_info], config, offset, budget_s, t0,
                       stacked=False, evaluate=evaluate, trainer=trainer, resume=latest is not None)[0]


def _run_chunks(chunk, state, folders: list, env_infos: list, config, offset: float, budget_s, t0,
                stacked: bool, evaluate=None, trainer=None, resume: bool = False) -> list:
    """Chunks until total env steps or budget; each member's metrics.jsonl and checkpoints in its folder.

    stacked: `state` carries a leading member axis (a vmapped population), else it is one run.
    evaluate: state -> one per-episode dict per member (the trainer's deterministic evaluation), run every
    `config.eval_every_chunks` chunks and once more at the end of the call (0: never); each member's
    "eval" records go to its metrics.jsonl and, with `config.keep_best`, its best policy so far to
    <folder>/best_policy/ (`agents.train.export_if_best`; `trainer` is the `make_train` result; a
    resumed run (`resume`) keeps the best of its earlier calls).
    Returns one train_with_budget-style dict per folder ("best_policy": its folder, or None).
    """
    from endojax.agents import checkpoint as ckpt
    from endojax.agents.seeds import unstack
    from endojax.agents.train import export_if_best, kept_best_score, summarize_episodes, time_box_allows_next_chunk

    member = unstack if stacked else (lambda tree, i: tree)
    for f in folders:
        f.mkdir(parents=True, exist_ok=True)
    eval_every = max(int(config.eval_every_chunks), 0) if evaluate is not None else 0
    best_dirs = [f / "best_policy" for f in folders] if eval_every and config.keep_best else []
    best = [kept_best_score(d) if resume else None for d in best_dirs]  # (a fresh run replaces a stale best)
    evaluated_at = None

    def run_eval(state, wall):
        nonlocal evaluated_at
        evaluated_at = steps(state)
        for i, (log, per_ep) in enumerate(zip(logs, evaluate(state))):
            rec = {"kind": "eval", "env_steps": evaluated_at, "wall_clock_s": wall, **summarize_episodes(per_ep)}
            log.write(json.dumps(rec) + "\n")
            log.flush()
            if best_dirs:
                best[i] = export_if_best(best_dirs[i], best[i], member(state, i), rec, trainer, env_info=env_infos[i])

    def save(state):
        return [ckpt.save_checkpoint(f, member(state, i), config=config, env_info=info,
                                     include_replay=config.checkpoint_replay, keep=config.keep_checkpoints,
                                     wall_clock_s=offset + time.perf_counter() - t0)
                for i, (f, info) in enumerate(zip(folders, env_infos))]

    def steps(state) -> int:  # (the members step together)
        return int(np.asarray(state.env_steps).reshape(-1)[0])

    total = int(config.total_env_steps)
    every = max(int(config.checkpoint_every_chunks), 0)
    per_chunk = config.env_steps_per_chunk if eval_every else None
    n_chunks = 0
    logs = [open(f / "metrics.jsonl", "a") for f in folders]
    try:
        while steps(state) < total:
            tc = time.perf_counter()
            state, m = chunk(state)
            m = jax.device_get(m)
            dt, wall = time.perf_counter() - tc, offset + time.perf_counter() - t0
            for i, log in enumerate(logs):
                log.write(json.dumps(_chunk_log(member(m, i), dt, wall)) + "\n")
                log.flush()
            n_chunks += 1
            # (by the run's chunk index, as `train`: the same schedule across resumed calls)
            if eval_every and (steps(state) // per_chunk) % eval_every == 0:
                run_eval(state, offset + time.perf_counter() - t0)
            if not time_box_allows_next_chunk(time.perf_counter() - t0, dt, budget_s):
                break
            if every and n_chunks % every == 0 and steps(state) < total:
                save(state)
        if eval_every and evaluated_at != steps(state):  # the policy the call ends with is a candidate too
            run_eval(state, offset + time.perf_counter() - t0)
    finally:
        for log in logs:
            log.close()
    paths = save(state)
    return [{"finished": steps(state) >= total, "env_steps": steps(state), "checkpoint": str(p),
             "wall_clock_s": time.perf_counter() - t0, "summary": None,
             "best_policy": str(best_dirs[i]) if best_dirs and best[i] is not None else None}
            for i, p in enumerate(paths)]


def make_targets_train(env, config, targets):
    """`agents.seeds.make_variant_train` with one member per target: member m's environments draw
    only targets[m] (`NavigationEnv.with_target_ids`). Build it once to call
    `train_targets_with_budget(..., trainer=)` several times in one process."""
    from endojax.agents.seeds import make_variant_train

    ids = env.target_ids_of(tuple(targets))[:, None]  # (M, 1)
    return make_variant_train(env, config, lambda e, a: e.with_target_ids(a), ids)


def train_targets_with_budget(env, config, run_dir: str | Path, targets, *, budget_s: Optional[float] = None,
                              env_name: Optional[str] = None, trainer=None) -> dict:
    """One policy per target, trained together as one vmapped program, into run_dir/<target>/.

    `agents.seeds.make_variant_train` with `env.with_target_ids`: member t draws only target t; every
    member has the same config and initial key. Each folder is a standard run folder (checkpoints,
    metrics.jsonl; `load_policy_params` and `export_policy` work on it), named by target.
    Resumes from the newest checkpoint every target has; time-boxed as train_with_budget with
    trainer_eval=False: each member's deterministic evaluation on its own target every
    `config.eval_every_chunks` chunks and at the end of each call (0: none), and with `config.keep_best`
    each target's best policy in <target>/best_policy/. Returns {target: train_with_budget's dict}.
    trainer: `make_targets_train(env, config, targets)` (total_env_steps may differ), built once
    for several calls in one process: they then trace and compile once (a second build in the same
    process traces anew and misses the compilation cache, as JAX numbers the inner functions of a
    second trace differently).
    """
    from endojax.agents import checkpoint as ckpt
    from endojax.agents.seeds import common_checkpoints, restore_members, unstack
    from endojax.agents.train import describe_env

    targets = tuple(targets)
    if trainer is not None and (
            trainer.trainer.env is not env or trainer.variant_args is None
            or trainer.config.replace(total_env_steps=config.total_env_steps) != config
            or not np.array_equal(np.asarray(trainer.variant_args), env.target_ids_of(targets)[:, None])):
        raise ValueError("train_targets_with_budget(trainer=...): the trainer was built for another env, "
                         "config or set of targets.")
    run_dir = Path(run_dir)
    folders = [run_dir / t for t in targets]
    infos = [describe_env(env, f"{env_name or type(env).__name__} [{t}]") for t in targets]
    total = int(config.total_env_steps)
    held = [ckpt.latest_checkpoint(f) for f in folders]
    if any(h is not None for h in held):
        if not all(h is not None for h in held):
            missing = [t for t, h in zip(targets, held) if h is None]
            raise ckpt.CheckpointError(f"{run_dir}: targets {missing} have no checkpoint while the others do; "
                                       "start a new run directory or train them alone.")
        held = common_checkpoints(folders)
        manifests = [ckpt.read_manifest(h) for h in held]
        if all(int(m["env_steps"]) >= total for m in manifests):
            return {t: {"finished": True, "env_steps": int(m["env_steps"]), "checkpoint": str(h),
                        "wall_clock_s": 0.0, "summary": None} for t, m, h in zip(targets, manifests, held)}
    t0 = time.perf_counter()
    st = trainer or make_targets_train(env, config, targets)
    state = st.init()
    offset = 0.0
    if held[0] is not None:
        state, offset = restore_members(state, held, [config] * len(held), infos)

    def evaluate(s):  # (each member on its own target's episodes)
        per_ep = jax.device_get(st.evaluate(s))
        return [unstack(per_ep, i) for i in range(len(targets))]

    res = _run_chunks(st.chunk, state, folders, infos, config, offset, budget_s, t0, stacked=True,
                      evaluate=evaluate, trainer=st.trainer, resume=held[0] is not None)
    return dict(zip(targets, res))


def _chunk_log(m: dict, chunk_s: float, wall_s: float) -> dict:
    """One metrics.jsonl record of a chunk: episode means of the `*_sum` statistics and the losses."""
    n = float(m.get("episodes", 0.0))
    rec = {"kind": "train", "env_steps": int(m["env_steps"]), "grad_steps": int(m["grad_steps"]),
           "episodes": int(n), "chunk_s": chunk_s, "wall_clock_s": wall_s}
    for k, v in m.items():
        if k.endswith("_sum") and n > 0:
            rec[f"episode_{k[:-4]}"] = float(v) / n
        elif k in ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "learning_rate") and m.get("updated_unrolls", 0) > 0:
            rec[k] = float(v)
    return rec


def results_dir(out: Optional[str | Path], experiment: str) -> Path:
    """`out` if given, else results/<experiment>/<UTC timestamp>/ (created)."""
    path = Path(out) if out else Path("results") / experiment / time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    path.mkdir(parents=True, exist_ok=True)
    return path


def hardware() -> dict:
    from endojax.agents.train import hardware_description

    return hardware_description()


def to_jsonable(x):
    """numpy scalars/arrays -> Python floats/lists (nan stays nan; json writes NaN)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def enable_compilation_cache(path: Optional[str] = ".jax_cache") -> None:
    """Persistent XLA cache (MJX programs take minutes to compile on CPU); None or "" leaves it off."""
    if path and jax.config.jax_compilation_cache_dir is None:
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# ----------------------------------------------------------------------------- experiment presets
TARGETS = ("bct", "lcca", "lsa")  # brachiocephalic, left common carotid, left subclavian
HELD_OUT_SEED = 2026  # generated arches for the generalisation row (training uses only the default arch)


# NMPC distance-to-centreline bound used by the experiments [mm]. NMPCConfig's 2 mm default is
# infeasible from the env's start state: the J-tip lies 10.9 mm from the projected centreline at
# reset (default arch, all three targets), so the refined wire never advanced (quick run: path
# ratio ~0 at every lambda). 12 mm admits the start and stays within the aortic lumen (radius
# 11-16 mm); it does not bound the tip inside the 3-6 mm branches (a per-point, radius-aware
# bound would; see docs/experiments.md).
D_MAX_MM = 12.0
# Scale of the NMPC's state weights Q in the experiments (NMPCConfig's Q times this). With the
# default Q the reference term saturates the refinement from lambda ~0.05 on (intervention at 0.1
# is 87% of that at 1, 360 solves on env states), so a lambda sweep over [0, 1] mostly measures
# one controller. Scaling Q by s is the same as mapping lambda to s*lambda/(1 - lambda + s*lambda);
# 0.03 puts half the authority (the intervention between lambda 0 and 1) at lambda = 0.3, between
# the paper's "little correction below 0.2" and "MPC-dominated above 0.4": 8% at 0.05, 21% at 0.1,
# 52% at 0.3, 75% at 0.5 (benchmarks/raw/cpu_session10_2026-12-14/nmpc_authority_vs_lambda.txt).
NMPC_STATE_WEIGHT_SCALE = 0.03
# The experiments' tip model and reference: the heading of the projected centreline at the tip instead of
# the J's pointing (NMPCConfig.tip_heading="lumen", a deviation from the method's model), a 5-step horizon
# (0.67 s) and the reference at the insertion limit (35 mm/s; NMPCConfig's 15). With the method's model
# (tip heading, H 20, 15 mm/s) the straight-line prediction along the J leaves the 12 mm tube and the
# refinement brakes: the `cpu` preset's LSA policy (CPU, 20 episodes) refined at lambda 0.1 arrived 1/20
# against 20/20 plain; with these settings (50 episodes, v_min 0 then) 49-50/50 at lambda 0-0.4 with 3-10% fewer steps
# (sampled policy: 14-19%), 0/50 at 0.5, and at 0.1 a narrower spread of 20 rollouts from one start; an
# LCCA policy (50 episodes) arrived 30/50 at lambda 0.2 against 18/50 plain (the method's model: 0/50)
# (benchmarks/raw/cpu_session15_2026-12-14/, docs/experiments.md "The lumen heading with a learned policy").
EXPERIMENT_REFINE_MODEL = dict(tip_heading="lumen", horizon=5, v_ref_mm_s=35.0)


# The refinement may retract at the env's limit (v_min = -v_max; `nmpc_config_for_env`). Until session 15
# the experiments forbade it (v_min 0: with the env before commit a8dcfef every refined quick episode failed,
# and before the retraction guard's fix a refined SAC policy failed 5 of 6 LCCA episodes). Re-measured with
# learned policies (CPU, 50 episodes each, benchmarks/raw/cpu_session15_2026-12-14/): the LSA policy refined
# as with v_min 0 (50/50 at lambda 0.2-0.3, 7.5-9.8% fewer steps); the LCCA policy, sampled, arrived 24-27/50
# at lambda 0.1-0.2 (plain 29/50) where v_min 0 stalled it to 6/50 (it retracts to re-aim the J).
def _experiment_nmpc_kw(**settings) -> tuple:
    """The experiments' NMPC overrides: EXPERIMENT_REFINE_MODEL, `settings`, then d_max and the scaled
    state weights (the actuator limits come from the env: `nmpc_config_for_env`)."""
    base = nmpc.NMPCConfig()
    q = {f: getattr(base, f) * NMPC_STATE_WEIGHT_SCALE
         for f in ("q_position_per_mm2", "q_velocity_s2_per_mm2", "q_heading_per_rad2")}
    return tuple({**EXPERIMENT_REFINE_MODEL, **settings, "d_max_mm": D_MAX_MM, **q}.items())


@dataclasses.dataclass(frozen=True)
class ExperimentPreset:
    """Sizes shared by the three experiment scripts (so that quick runs share compiled programs).

    env_kw: make_env keywords (wire and task) on top of targets=TARGETS; train: the SAC
    TrainConfig (DDPG: the same with algorithm="ddpg"); episodes: evaluation episodes per row;
    rollouts: stochastic rollouts of the trajectory study; block: lanes per compiled rollout call;
    lambdas: the ablation grid; lambda_selected: the weight of "ours"; nmpc_kw: NMPCConfig
    overrides; held_out_arches: generated arches of the generalisation row; trainer_eval: see
    train_with_budget; budget_s: default time box of one training command [s].
    """

    name: str
    env_kw: tuple
    train: Any
    episodes: int
    rollouts: int
    block: int
    lambdas: tuple
    lambda_selected: float
    nmpc_kw: tuple
    held_out_arches: int
    trainer_eval: bool
    budget_s: Optional[float]

    def train_config(self, algorithm: str):
        return self.train if algorithm == "sac" else self.train.replace(algorithm="ddpg")


def _presets() -> dict:
    from endojax.agents.train import train_preset

    quick = ExperimentPreset(
        name="quick",
        # 7-segment wire and 12-step episodes: the MJX programs compile in about a minute on CPU. The grid SDF
        # (as the CPU training preset): 12.5x the analytic union's env steps/s for 16 lanes of this wire on the
        # 2-core EPYC (346 against 27.6, session 31); the quick tests' group ran in 388 s against 450 s (1 mm: 407 s).
        # Its 0.5 mm grid (100 MB, embedded as a constant in every compiled program) takes ~18 s to build.
        env_kw=(("max_steps", 12), ("n_body", 4), ("n_tip", 3), ("sdf", "grid")) + MILD_RANDOMISATION,
        train=train_preset("cpu-toy", num_envs=4, unroll_length=8, episode_length=12, replay_capacity_episodes=20,
                           learning_starts_env_steps=64, random_actions_env_steps=64, total_env_steps=256,
                           unrolls_per_chunk=2, eval_every_chunks=0, eval_episodes=4, checkpoint_every_chunks=0,
                           update_to_data=1 / 8),
        # The NMPC dominates the CPU rollout time (~10 ms a solve): few iterations (and the full preset's H 5).
        episodes=3, rollouts=6, block=16, lambdas=(0.0, 0.1, 0.5, 1.0), lambda_selected=0.1,
        # The starts as before "alternate" joined the default (1.25x the solves for the cold-solve quality
        # that these rollouts, warm-started after their first step, do not need).
        nmpc_kw=_experiment_nmpc_kw(outer_iterations=2, inner_iterations=10, homotopy_rounds=1,
                                    homotopy_iterations=10, starts=("reference", "still", "retract")),
        held_out_arches=2, trainer_eval=False, budget_s=None,
    )
    full = ExperimentPreset(
        name="full",
        # One GPU for about 30 minutes in all: the gpu-arch training preset (10-segment wire,
        # 2048 envs, 3M env steps; it learned the LCCA alone in 1.2M steps on an H200,
        # benchmarks/train_gpu-arch-10seg-lccafix_*) with the three targets.
        env_kw=(("max_steps", 200), ("n_body", 6), ("n_tip", 4)) + MILD_RANDOMISATION,
        # stagger_episode_starts: the first full run's 2048 envs reset together and its logged success
        # swung 20% <-> 95% between chunks (docs/experiments.md).
        train=train_preset("gpu", num_envs=2048, episode_length=200, replay_capacity_episodes=20_000,
                           total_env_steps=3_000_000, eval_episodes=50, eval_every_chunks=2,
                           checkpoint_every_chunks=8, stagger_episode_starts=True),
        episodes=50, rollouts=20, block=600, lambdas=tuple(round(0.1 * i, 1) for i in range(11)),
        # trainer_eval=False: no random-policy evaluation and no summary (the experiments evaluate with their
        # own rollouts); the deterministic evaluation every 2 chunks (262k env steps) keeps each run's best
        # policy, which the experiments then use (`policy_source`): in session 25 the per-target LCCA policy
        # succeeded in 99.9% of its sampled training episodes at the end but 0/20 deterministically (path 0.95).
        # The fast solver (NMPCConfig.fast: warm start only, 15 iterations), which docs/nmpc.md names for
        # rollouts. Against the accurate default, the first full run's SAC policy on CPU (6 episodes each,
        # lambda 0.1): LSA 6/6 both, 68-78 steps against 62-76; LCCA 0/6 both, no failure and path ratio 0.73
        # against 2 failures and 0.13-0.28; rollout 1.7x faster, compile 55 s against 75 s
        # (benchmarks/raw/gpu_h200_session9_2026-12-13/cpu_refined_fast_vs_accurate.txt). That first run used
        # the accurate default and the unscaled state weights.
        # The reference follows the intent's speed (v_ref_mode "intent", at most 35 mm/s) and ours refines at
        # lambda 0.7 (the method's 0.1 was its best). Chosen on the LSA ablation of seed 0 (session 29, H200,
        # per-target policies, 50 episodes a row: 100% at 0.6-0.8 with 14-20% fewer steps, a dip to 32-84% at
        # 0.3-0.5), then tested on seed 1's comparison episodes: ours 50/50 in 32.8 steps against SAC's 41.1
        # (p 3.5e-45). At lambda 0.1 ours took 7% more steps; with the fixed 35 mm/s reference it arrived 2/50
        # (session 27). benchmarks/experiments_full_nvidia-h200_2026-12-24_intent/, docs/experiments.md.
        lambda_selected=0.7, nmpc_kw=_experiment_nmpc_kw(**nmpc.FAST_SETTINGS, v_ref_mode="intent"),
        held_out_arches=16,
        trainer_eval=False,
        budget_s=400.0,
    )
    return {"quick": quick, "full": full}


def experiment_preset(quick: bool) -> ExperimentPreset:
    return _presets()["quick" if quick else "full"]


def experiment_env(preset: ExperimentPreset, tree=None):
    """The experiments' env: `tree` (default: the shipped default arch) with the three targets."""
    from endojax.anatomy.arch import default_arch
    from endojax.env.navigation import make_env

    return make_env(default_arch() if tree is None else tree, targets=TARGETS, **dict(preset.env_kw))


def held_out_bank(preset: ExperimentPreset):
    """A bank of generated arches (types I, II, IV cycled) never used in training."""
    from endojax.anatomy.arch import ArchConfig, make_bank, random_configs

    configs = random_configs(preset.held_out_arches, seed=HELD_OUT_SEED)
    assert ArchConfig() not in configs, "the default (training) arch must not be in the held-out bank"
    return make_bank(configs), configs


def experiment_nmpc_config(env, preset: ExperimentPreset, overrides=()) -> nmpc.NMPCConfig:
    """The experiments' NMPC (`nmpc_config_for_env` with the preset's `nmpc_kw`), then `overrides`:
    "KEY=VALUE" strings (`--nmpc` on the command line; values as Python literals, else strings)."""
    kw = {**dict(preset.nmpc_kw),
          **parse_overrides(overrides, field_names(nmpc.NMPCConfig), flag="--nmpc", what="NMPCConfig")}
    return nmpc_config_for_env(env, **kw)


def add_common_args(ap) -> None:
    """CLI arguments every experiment script takes."""
    ap.add_argument("--quick", action="store_true", help="tiny CPU-sized run (CI, a few minutes)")
    ap.add_argument("--out", default=None, help="results folder (default results/<experiment>/<UTC time>/)")
    ap.add_argument("--run-root", default=None,
                    help="training runs folder shared by the experiments (default runs/experiments/<quick|full>); "
                         "<run-root>/sac and <run-root>/ddpg are trained there or resumed")
    ap.add_argument("--checkpoint", "--policy", dest="checkpoint", default=None,
                    help="SAC policy to evaluate: policy folder, checkpoint or run folder (skips training)")
    ap.add_argument("--budget-s", type=float, default=None,
                    help="time box of the training in this command [s] (full default 400; re-run to resume)")
    ap.add_argument("--total-env-steps", type=int, default=None,
                    help="training length per algorithm (default: preset, full 3M); pass the same value on every call")
    ap.add_argument("--train-only", action="store_true", help="train / resume the policies, then stop")
    ap.add_argument("--seed", type=int, default=0, help="seed of the evaluation reset and policy keys")
    ap.add_argument("--episodes", type=int, default=None, help="evaluation episodes per row (default: preset)")
    ap.add_argument("--block", type=int, default=None,
                    help="lanes per compiled rollout call (default: preset, full 600; smaller on a CPU)")
    ap.add_argument("--no-cache", action="store_true", help="no persistent compilation cache (.jax_cache)")
    ap.add_argument("--nmpc", action="append", default=[], metavar="KEY=VALUE",
                    help="override an NMPCConfig field of the refinement (repeatable), e.g. --nmpc tip_heading=lumen "
                         "--nmpc horizon=5")
    ap.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a make_env keyword of the experiments' env (repeatable; NavigationConfig or "
                         "GuidewireConfig field), e.g. --env-set action_noise_std=0.0 to evaluate in a policy's "
                         "training env; training here uses it too")
    ap.add_argument("--train-set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a TrainConfig field of the training here (repeatable; both algorithms), e.g. "
                         "--train-set checkpoint_replay=False --train-set eval_every_chunks=4")
    ap.add_argument("--per-target", action="store_true",
                    help="one policy per target and algorithm (trained together, one vmapped program; "
                         "<run-root>/<algo>/<target>/) instead of one policy for the three targets; the ablation "
                         "and the trajectory study train or load only their --target's")


def policy_env_differences(pol: LoadedPolicy, env, label: str = "policy") -> dict:
    """Where the env a loaded policy was trained in (its policy.json provenance) differs from `env`:
    `agents.train.env_config_differences`, also printed, since a policy evaluated in another env than its
    own measures its robustness, not its training (e.g. the session-24 LCCA policy: 50/50 in its env, 21/30
    with the experiments' randomisation)."""
    from endojax.agents.train import describe_env, env_config_differences

    diff = env_config_differences(pol.meta.get("provenance", {}).get("env", {}), describe_env(env))
    if diff:
        print(f"[{label}] evaluated in another env than it was trained in (trained -> now): "
              + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in diff.items()), flush=True)
    return diff


def provide_policy(algorithm: str, args, preset: ExperimentPreset, env, checkpoint: Optional[str] = None,
                   targets: Optional[tuple] = None):
    """(LoadedPolicy or None if its training is unfinished, provenance dict).

    With `checkpoint` the policy is loaded; otherwise <run-root>/<algorithm> is trained or resumed
    (time-boxed by --budget-s) and loaded once it has reached its total env steps. A run folder's kept
    best policy (`best_policy/`) is loaded in place of its final one (`policy_source`; provenance
    "selected" says which, and printed).
    With --per-target: ({target: LoadedPolicy} or None, provenance), one policy per target from
    <run-root>/<algorithm>/<target>/ (trained together by `train_targets_with_budget`); only `targets`
    (default: all of TARGETS) are trained, or, from a `checkpoint` (then a folder holding one policy or run
    folder per target), loaded: a study of one target needs only that target's policy.
    """
    per_target = bool(getattr(args, "per_target", False))
    wanted = TARGETS if targets is None else tuple(targets)
    unknown = [t for t in wanted if t not in TARGETS]
    if per_target and unknown:
        raise ValueError(f"provide_policy: unknown targets {unknown}; the experiments' targets are {TARGETS}")
    if checkpoint:
        if per_target:
            chosen = {t: _selected_policy(Path(checkpoint) / t, f"{algorithm} {t}") for t in wanted}
            pols = {t: p for t, (p, _) in chosen.items()}
            specs = {t: p.spec for t, p in pols.items()}
            if len(set(specs.values())) > 1:  # (one compiled rollout program serves all targets)
                raise ValueError(f"--per-target --checkpoint {checkpoint}: the targets' policies differ in network "
                                 f"or normalisation: {specs}")
            return pols, {"source": str(checkpoint), "trained_here": False, "per_target": True,
                          "policy_folder": {t: str(p.folder) for t, p in pols.items()},
                          "selected": {t: sel for t, (_, sel) in chosen.items()},
                          "env_differences": {t: policy_env_differences(p, env, f"{algorithm} [{t}]")
                                              for t, p in pols.items()}}
        pol, sel = _selected_policy(checkpoint, algorithm)
        return pol, {"source": str(checkpoint), "policy_folder": str(pol.folder), "trained_here": False,
                     "selected": sel, "env_differences": policy_env_differences(pol, env, algorithm)}
    root = Path(args.run_root or f"runs/experiments/{preset.name}")
    run_dir = root / algorithm
    budget = args.budget_s if args.budget_s is not None else preset.budget_s
    config = preset.train_config(algorithm)
    if args.total_env_steps:
        config = config.replace(total_env_steps=int(args.total_env_steps))
    if per_target:
        runs = train_targets_with_budget(env, config, run_dir, wanted, budget_s=budget,
                                         env_name=f"NavigationEnv(default arch, {preset.name})")
        # (the targets step together: one env-step count, finished flag and wall clock)
        t = {**runs[wanted[0]], "checkpoint": {k: r["checkpoint"] for k, r in runs.items()}}
    else:
        t = train_with_budget(env, config, run_dir, budget_s=budget, trainer_eval=preset.trainer_eval,
                              env_name=f"NavigationEnv(default arch, {'/'.join(TARGETS)}, {preset.name})")
    info = {"source": str(run_dir), "checkpoint": t["checkpoint"], "env_steps": t["env_steps"],
            "total_env_steps": int(config.total_env_steps), "per_target": per_target,
            "finished": t["finished"], "train_wall_clock_s_this_call": t["wall_clock_s"], "trained_here": True}
    print(f"[{algorithm}{' per target' if per_target else ''}] {run_dir}: {t['env_steps']} env steps"
          f"{' each' if per_target else ''}, {'finished' if t['finished'] else 'NOT finished'} "
          f"({t['wall_clock_s']:.0f} s this call)", flush=True)
    if not t["finished"]:
        return None, info
    if per_target:
        # (the final policy is exported to <target>/policy either way, as the device scripts send it back)
        chosen = {k: _selected_policy(run_dir / k, f"{algorithm} {k}", load_policy_params(
            runs[k]["checkpoint"], export_dir=run_dir / k / "policy")) for k in wanted}
        pols = {k: p for k, (p, _) in chosen.items()}
        info["policy_folder"] = {k: str(p.folder) for k, p in pols.items()}
        info["selected"] = {k: sel for k, (_, sel) in chosen.items()}
        return pols, info
    pol, sel = _selected_policy(run_dir, algorithm, load_policy_params(t["checkpoint"], export_dir=run_dir / "policy"))
    info.update(policy_folder=str(pol.folder), selected=sel)
    return pol, info


def policy_source(folder: str | Path) -> tuple[Path, dict]:
    """(what to load, how it was chosen) for a policy, checkpoint or run folder: a run folder's
    `best_policy/` (`TrainConfig.keep_best`: the policy of its best deterministic evaluation) when it has
    one, else the folder itself (its final policy). The dict: {"selected": "best_policy" or "final"} and,
    for the best, the evaluation that chose it (env_steps, success_rate, return_mean, path_ratio_mean)."""
    folder = Path(folder)
    best = folder / "best_policy"
    if (best / "policy.json").exists() and (best / "best.json").exists():
        rec = json.loads((best / "best.json").read_text())
        keys = ("env_steps", "success_rate", "return_mean", "path_ratio_mean", "episodes")
        return best, {"selected": "best_policy", **{k: rec[k] for k in keys if k in rec}}
    return folder, {"selected": "final"}


def _selected_policy(folder: str | Path, label: str, final: Optional[LoadedPolicy] = None):
    """(LoadedPolicy, selection) of `policy_source(folder)`: the kept best policy (announced), else `final`
    (default: loaded from the folder)."""
    path, sel = policy_source(folder)
    if sel["selected"] == "final":
        return (final if final is not None else load_policy_params(path)), sel
    print(f"[{label}] the kept best policy: {sel.get('env_steps')} env steps, deterministic success "
          f"{sel.get('success_rate', float('nan')):.2f} at its evaluation", flush=True)
    return load_policy_params(path), sel


def setup(args):
    """(preset, env) for a parsed command line; turns on the persistent compilation cache."""
    if not args.no_cache:
        enable_compilation_cache(".jax_cache")
    preset = experiment_preset(args.quick)
    if args.block:
        preset = dataclasses.replace(preset, block=int(args.block))
    try:
        if getattr(args, "env_set", None):
            preset = with_env_overrides(preset, args.env_set)
        if getattr(args, "train_set", None):
            preset = with_train_overrides(preset, args.train_set)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    return preset, experiment_env(preset)


def with_env_overrides(preset: ExperimentPreset, overrides) -> ExperimentPreset:
    """`preset` with make_env keywords from "KEY=VALUE" strings (`--env-set`; NavigationConfig or
    GuidewireConfig fields) replacing or joining its env_kw, e.g. to evaluate a policy in the env it was
    trained in (results.json records the env keywords used). Raises ValueError on an unknown key and on
    `targets` (the experiments' three targets are fixed: TARGETS)."""
    from endojax.env.navigation import parse_env_overrides

    kw = parse_env_overrides(overrides, exclude={"targets"})
    return dataclasses.replace(preset, env_kw=tuple({**dict(preset.env_kw), **kw}.items()))


def with_train_overrides(preset: ExperimentPreset, overrides) -> ExperimentPreset:
    """`preset` with TrainConfig fields from "KEY=VALUE" strings (`--train-set`), for both algorithms,
    e.g. checkpoint_replay=False for a run that will not be resumed (its budget-end checkpoint then skips
    the replay: ~40 s per policy on an H100). Raises ValueError on an unknown key and on `algorithm`
    (set per algorithm by the scripts) and `total_env_steps` (--total-env-steps)."""
    from endojax.agents.train import TrainConfig

    kw = parse_overrides(overrides, field_names(TrainConfig) - {"algorithm", "total_env_steps"},
                         flag="--train-set", what="TrainConfig")
    return dataclasses.replace(preset, train=preset.train.replace(**kw))


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(to_jsonable(obj), indent=2))


def fmt_ms(d: dict, digits: int = 3) -> str:
    """'mean +- std' of a mean_std dict ('-' when empty)."""
    if not d or d.get("n", 0) == 0 or not np.isfinite(d["mean"]):
        return "-"
    return f"{d['mean']:.{digits}f} +- {d['std']:.{digits}f}"


def write_training_status(args, provenance: dict) -> None:
    """With --out: train_status.json (what was trained, how far, where; the trainer's summary)."""
    if not args.out:
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summaries = {}
    for algo, p in (provenance.items() if "source" not in provenance else [("sac", provenance)]):
        src = Path(p.get("source", ""))
        if (src / "summary.json").exists():
            summaries[algo] = json.loads((src / "summary.json").read_text())
    write_json(out / "train_status.json", {"policies": provenance, "trainer_summaries": summaries,
                                            "hardware": hardware()})
