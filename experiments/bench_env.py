"""Benchmark the batched navigation environment: steps/s against batch size and wire length; stability runs.

Each configuration compiles one jitted `lax.scan` of `--steps` control steps over a vmapped batch of
environments with random actions and automatic reset, times it after a warm-up, and records compile time and
peak device memory. Configurations run in the order given (segments outer, batches inner) and the JSON and
markdown are rewritten after each one, so a run stopped by `--budget-s` or a time limit keeps what it measured.

    python experiments/bench_env.py --out benchmarks/                                  # CPU defaults
    python experiments/bench_env.py --segments 20,10 --batches 1024,4096,8192 --budget-s 330 --out $OUT
    python experiments/bench_env.py --stress-env-steps 1000000 --batches 8192 --segments 20 --out $OUT
    python experiments/bench_env.py --trace --batches 4096 --segments 10 --steps 2 --sdf tree,grid --out $OUT

`--trace` runs the rollout under the JAX profiler and writes env_trace_<device>.json and .md: the kernel time and
launches per call summed over the physics step's stages (`physics.PHYSICS_SCOPES`), the busy fraction (kernel time
over wall time) and the top kernels (`endojax.kernel_profile`).

`--stress-env-steps N` skips the throughput table and instead runs at least N random-action env steps (the
first batch and segment count given), counting failures (non-finite state, or a capsule more than
`max_penetration_mm` past the wall) and recording the deepest penetration of any step that did not fail,
with the failures binned by the episode step they happened at and by the inserted length before them, so that
a GPU run says where to look (`failures_by_episode_step`, `failures_by_inserted_mm`: bin edges and counts).

Writes <out>/env_<device>[_<tag>].json (one record per configuration: device, batch, n_segments, substeps,
timestep_s, sdf, compile_s, env_steps_per_s, physics_steps_per_s, peak_memory_bytes, failures, ...) and .md.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from endojax import kernel_profile
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import NavigationEnv, make_env, parse_env_overrides
from endojax.sim import physics as physics_lib
from experiments_common import device_name, device_slug


def peak_memory_bytes() -> int:
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        return int(stats["peak_bytes_in_use"])
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # CPU: process peak RSS


# Bin edges of the stress run's failure histograms (a failure at value x counts in the bin edges[i-1] <= x < edges[i]).
STEP_EDGES = (10, 25, 50, 75, 100, 125, 150, 200)  # episode step of the failure
INSERTED_EDGES_MM = (25.0, 50.0, 75.0, 100.0, 150.0, 200.0, 300.0)  # inserted length before the failing step [mm]


def binned_counts(values: jax.Array, mask: jax.Array, edges) -> jax.Array:
    """(len(edges) + 1,) float counts of `values` (N,) where `mask` (N,) is set, binned by `edges` (ascending):
    bin 0 holds values below edges[0], the last bin values at or above edges[-1]."""
    idx = jnp.searchsorted(jnp.asarray(edges, values.dtype), values, side="right")
    return jnp.zeros((len(edges) + 1,), jnp.float32).at[idx].add(mask.astype(jnp.float32))


def make_rollout(env: NavigationEnv, batch: int, steps: int):
    """jit(rng) -> (final states, totals): `steps` control steps of random actions (insertion mostly forward,
    the hard case for the wall) with automatic reset of ended episodes.

    totals: failures, episodes ended, non-finite failures, the deepest penetration of a step that did not fail
    [mm], and the failures binned by episode step (`STEP_EDGES`) and by inserted length (`INSERTED_EDGES_MM`).
    """
    reset = jax.vmap(env.reset)
    step = jax.vmap(env.step)

    def run(rng):
        k0, rng = jax.random.split(rng)
        state = reset(jax.random.split(k0, batch))

        def body(carry, _):
            state, rng, tot = carry
            rng, ka, kr = jax.random.split(rng, 3)
            action = jax.random.uniform(ka, (batch, 2), minval=-1.0, maxval=1.0)
            action = action.at[:, 0].set(jnp.abs(action[:, 0]) * 0.8 + 0.2)  # mostly forward
            nxt = step(state, action)
            failed = nxt.metrics["failure"]
            tot = {
                "failures": tot["failures"] + jnp.sum(failed),
                "episodes_ended": tot["episodes_ended"] + jnp.sum(nxt.done),
                "failures_nonfinite": tot["failures_nonfinite"] + jnp.sum(nxt.metrics["failure_nonfinite"]),
                "penetration_max_ok_mm": jnp.maximum(tot["penetration_max_ok_mm"], jnp.max(
                    jnp.where(failed > 0, -jnp.inf, nxt.metrics["penetration_max_mm"]))),
                # A failed step keeps the last good state, so inserted_mm is the length before it.
                "by_step": tot["by_step"] + binned_counts(nxt.metrics["steps"], failed > 0, STEP_EDGES),
                "by_inserted": tot["by_inserted"] + binned_counts(nxt.metrics["inserted_mm"], failed > 0,
                                                                  INSERTED_EDGES_MM),
            }
            fresh = reset(jax.random.split(kr, batch))
            done = nxt.done.astype(bool)
            nxt = jax.tree_util.tree_map(
                lambda f, n: jnp.where(done.reshape((-1,) + (1,) * (n.ndim - 1)), f, n), fresh, nxt)
            return (nxt, rng, tot), None

        zero = jnp.zeros((), jnp.float32)
        tot = {"failures": zero, "episodes_ended": zero, "failures_nonfinite": zero,
               "penetration_max_ok_mm": jnp.asarray(-jnp.inf, jnp.float32),
               "by_step": jnp.zeros((len(STEP_EDGES) + 1,), jnp.float32),
               "by_inserted": jnp.zeros((len(INSERTED_EDGES_MM) + 1,), jnp.float32)}
        (state, _, tot), _ = jax.lax.scan(body, (state, rng, tot), None, length=steps)
        return state, tot

    return jax.jit(run)


def _accumulate(acc: dict | None, tot: dict) -> dict:
    """Sum one call's totals (host floats and lists) into `acc` (the deepest penetration: a maximum)."""
    host = {k: (np.asarray(v).tolist()) for k, v in tot.items()}
    if acc is None:
        return host
    out = {}
    for k, v in host.items():
        if k == "penetration_max_ok_mm":
            out[k] = max(acc[k], v)
        elif isinstance(v, list):
            out[k] = [a + b for a, b in zip(acc[k], v)]
        else:
            out[k] = acc[k] + v
    return out


def _totals_record(acc: dict) -> dict:
    return {"failures": acc["failures"], "failures_nonfinite": acc["failures_nonfinite"],
            "episodes_ended": acc["episodes_ended"], "penetration_max_ok_mm": acc["penetration_max_ok_mm"],
            "failures_by_episode_step": {"edges": list(STEP_EDGES), "counts": acc["by_step"]},
            "failures_by_inserted_mm": {"edges": list(INSERTED_EDGES_MM), "counts": acc["by_inserted"]}}


def _record(env: NavigationEnv, batch: int) -> dict:
    return {"batch": batch, "n_segments": env.wire.n_segments, "substeps": env.substeps,
            "timestep_s": env.wire.timestep_s, "sdf": env.config.sdf,
            "contact_slots": int(env.physics.mj_model.npair), "solver_iterations": env.wire.solver_iterations,
            "ls_iterations": env.wire.ls_iterations}


def _progress(msg: str) -> None:
    # to stderr as each phase ends, so that a run cut off by a time limit still says how far it got
    print(f"[bench_env {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def bench_one(env: NavigationEnv, batch: int, steps: int, repeats: int) -> dict:
    run = make_rollout(env, batch, steps)
    t0 = time.perf_counter()
    compiled = run.lower(jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - t0
    _progress(f"batch {batch}: compiled in {compile_s:.1f} s")
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(jax.random.PRNGKey(1)))  # warm-up
    _progress(f"batch {batch}: warm-up call of {steps} steps in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    acc = None
    for r in range(repeats):
        acc = _accumulate(acc, compiled(jax.random.PRNGKey(2 + r))[1])
    wall = time.perf_counter() - t0
    env_steps = batch * steps * repeats
    return {**_record(env, batch), "compile_s": round(compile_s, 2), "env_steps_per_s": env_steps / wall,
            "physics_steps_per_s": env_steps * env.substeps / wall, "env_steps": env_steps, **_totals_record(acc),
            "peak_memory_bytes": peak_memory_bytes()}


def stress(env: NavigationEnv, batch: int, env_steps: int, chunk: int) -> dict:
    """At least `env_steps` random-action env steps in calls of `chunk` control steps; failure counts."""
    run = make_rollout(env, batch, chunk)
    t0 = time.perf_counter()
    compiled = run.lower(jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - t0
    _progress(f"stress, batch {batch}: compiled in {compile_s:.1f} s")
    n_calls = max(1, -(-env_steps // (batch * chunk)))
    acc = None
    t0 = time.perf_counter()
    for r in range(n_calls):
        acc = _accumulate(acc, compiled(jax.random.PRNGKey(100 + r))[1])
        print(f"stress call {r + 1}/{n_calls}: failures so far {acc['failures']:.0f}", flush=True)
    wall = time.perf_counter() - t0
    done = batch * chunk * n_calls
    return {**_record(env, batch), "stress": True, "compile_s": round(compile_s, 2), "env_steps": done,
            **_totals_record(acc), "wall_s": wall, "env_steps_per_s": done / wall,
            "peak_memory_bytes": peak_memory_bytes()}


def stage_profile(env: NavigationEnv, batch: int, warm_steps: int = 10, repeats: int = 20) -> dict:
    """Seconds per call of each stage of one physics step (`physics.step`'s sequence), jit(vmap) at `batch`.

    The state is taken after `warm_steps` random-action control steps, so the wire touches the wall. Stages:
    tree passes (kinematics, com_pos, tendon, crb: position-dependent, once per body level each), the SDF
    contacts (collision + deepest points), constraint rows (make_constraint + speculative rows), the velocity
    and actuation passes (fwd_velocity: rne, a tree pass; actuators), the implicit constraint solve (factor
    M - dt dF/dv, Newton), and the integration. Each stage is compiled on its own, so the sum exceeds a fused
    step; the shares are what matters.
    """
    from mujoco import mjx

    from endojax.sim import contact as contact_lib
    from endojax.sim import physics as physics_lib

    phys = env.physics
    run = make_rollout(env, batch, warm_steps)
    state = run(jax.random.PRNGKey(7))[0]
    layout = phys.slot_layout
    cfg = env.wire

    def per_env(fn):
        def one(info, d):
            m, tree = env._model(info)
            return fn(m, d, env.sdf_fn(tree))
        return jax.jit(jax.vmap(one))

    def tree_passes(m, d, sdf):
        d = physics_lib.chain_kinematics(m, d, cfg.joint)
        d = mjx.com_pos(m, d)
        d = mjx.tendon(m, d)
        return mjx.crb(m, d)

    def contacts(m, d, sdf):
        d = mjx.collision(m, d)
        return contact_lib.write_sdf_contacts(m, d, sdf, layout, cfg.contact_samples, cfg.contact_refine)

    def rows(m, d, sdf):
        d, _, margin = contact_lib.write_sdf_contacts(m, d, sdf, layout, cfg.contact_samples, cfg.contact_refine)
        d = mjx.make_constraint(m, d)
        return contact_lib.speculative_rows(m, d, margin, phys.force_rows, phys.slot_bodies)

    def velocity(m, d, sdf):
        d = mjx.transmission(m, d)
        d = mjx.fwd_velocity(m, d)
        return mjx.fwd_actuation(m, d)

    def solve(m, d, sdf):
        d = d.replace(qfrc_smooth=d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator)
        return physics_lib._implicit_solve(m, d, cfg.integrator)

    def integrate(m, d, sdf):
        return mjx.euler(physics_lib._no_eulerdamp(m), d)

    def full(m, d, sdf):
        return phys.step(m, d, jnp.array([10.0, 0.0]), sdf)[0]

    stages = [("tree passes", tree_passes), ("SDF contacts", contacts), ("constraint rows", rows),
              ("velocity + actuation", velocity), ("constraint solve", solve), ("integrate", integrate),
              ("whole physics step", full)]
    d = state.pipeline_state
    out = {}
    for name, fn in stages:
        f = per_env(fn)
        res = f(state.info, d)
        jax.block_until_ready(res)
        t0 = time.perf_counter()
        for _ in range(repeats):
            r = f(state.info, d)
        jax.block_until_ready(r)
        out[name] = (time.perf_counter() - t0) / repeats
        # feed each stage the previous stage's output, as in the step
        if name != "whole physics step":
            d = res[0] if isinstance(res, tuple) else res
    return out


def trace_profile(env: NavigationEnv, batch: int, steps: int, calls: int = 3) -> kernel_profile.KernelProfile:
    """The measured kernels of `make_rollout`'s program (one compile), summed over the physics step's stages
    (`physics.PHYSICS_SCOPES`; "other": the env around it, the random actions and the resets)."""
    run = make_rollout(env, batch, steps)
    compiled = run.lower(jax.random.PRNGKey(0)).compile()
    return kernel_profile.profile_compiled(compiled, lambda i: (jax.random.PRNGKey(10 + i),),
                                           physics_lib.PHYSICS_SCOPES, calls=calls)


def segments_to_wire(n: int) -> dict:
    """A wire of n segments: about 40% in the fine tip, the rest in the graded body (20 = the default wire)."""
    n_tip = max(2, int(round(0.4 * n)))
    return {"n_body": n - n_tip, "n_tip": n_tip}


def write(records: list, out: Path, name: str, tag: str, steps: int):
    out.mkdir(parents=True, exist_ok=True)
    stem = f"env_{device_slug(name)}" + (f"_{tag}" if tag else "")
    (out / f"{stem}.json").write_text(json.dumps(records, indent=1))
    lines = [f"# Environment benchmark on {name}", "",
             f"Random actions with auto-reset, {steps} control steps per timed call, jax {jax.__version__}. "
             "Failures: non-finite state or a capsule more than 1 mm past the wall; the deepest penetration "
             "is over the steps that did not fail.", "",
             "| sdf | segments | slots | batch | substeps | compile s | env steps/s | physics steps/s | peak mem MiB "
             "| env steps | failures | deepest ok mm |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        lines.append(f"| {r['sdf']} | {r['n_segments']} | {r['contact_slots']} | {r['batch']} | {r['substeps']} | "
                     f"{r['compile_s']:.1f} | {r['env_steps_per_s']:,.0f} | "
                     f"{r.get('physics_steps_per_s', r['env_steps_per_s'] * r['substeps']):,.0f} | "
                     f"{r['peak_memory_bytes'] / 2**20:,.0f} | {r['env_steps']:,} | {r['failures']:.0f} | "
                     f"{r['penetration_max_ok_mm']:.2f} |" + (" (stress)" if r.get("stress") else ""))
    for r in records:
        if r.get("stress") and r.get("failures"):
            lines.append("")
            for key, label, unit in (("failures_by_episode_step", "episode step", ""),
                                     ("failures_by_inserted_mm", "inserted length before the step", " mm")):
                lines.append(f"Failures by {label} (batch {r['batch']}): " + histogram_text(r[key], unit) + ".")
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    return out / f"{stem}.json"


def histogram_text(hist: dict, unit: str = "") -> str:
    """'<10: 0, 10-25: 3, ..., >=200: 1' from {"edges": [...], "counts": [...]}."""
    e, c = hist["edges"], hist["counts"]
    names = [f"<{e[0]:g}{unit}"] + [f"{a:g}-{b:g}{unit}" for a, b in zip(e[:-1], e[1:])] + [f">={e[-1]:g}{unit}"]
    return ", ".join(f"{n}: {k:.0f}" for n, k in zip(names, c))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    on_gpu = jax.devices()[0].platform != "cpu"
    ap.add_argument("--batches", default="1024,4096,8192" if on_gpu else "1,16,64")
    ap.add_argument("--segments", default="20,10" if on_gpu else "10")
    ap.add_argument("--sdf", default="tree", help="comma list of \"tree\" (the env default: the analytic union) and \"grid\"")
    ap.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timestep", type=float, default=None, help="physics timestep [s] (default: the env's)")
    ap.add_argument("--budget-s", type=float, default=0.0, help="start no new configuration after this many "
                    "seconds (0: no limit); results are written after every configuration")
    ap.add_argument("--stress-env-steps", type=int, default=0, help="run a stability test of at least this many "
                    "env steps instead of the throughput table (first batch and segment count)")
    ap.add_argument("--stress-chunk", type=int, default=50, help="control steps per compiled stress call")
    ap.add_argument("--stages", action="store_true", help="profile the stages of one physics step instead "
                    "(first batch and segment count; per sdf mode); writes env_stages_<device>.json")
    ap.add_argument("--trace", action="store_true", help="instead: trace the first batch and segment count's "
                    "rollout (--steps control steps) with the JAX profiler and write its kernel time per physics "
                    "stage and its top kernels (env_trace_<device>.json and .md)")
    ap.add_argument("--env-set", "--set", dest="env_set", action="append", default=[], metavar="KEY=VALUE",
                    help="NavigationConfig or GuidewireConfig override, as train.py's --env-set, e.g. "
                    "solver_iterations=4 (repeatable); recorded in each row as `overrides`")
    ap.add_argument("--tag", default="", help="suffix of the output file names")
    ap.add_argument("--out", default="benchmarks")
    args = ap.parse_args(argv)
    env_overrides = parse_env_overrides(args.env_set)

    name = device_name()
    head = {"device": name, "overrides": env_overrides}  # the first keys of every row
    out = Path(args.out)
    tree = default_arch()
    batches = [int(b) for b in args.batches.split(",")]
    segments = [int(s) for s in args.segments.split(",")]
    start = time.perf_counter()
    records = []

    def env_for(nseg, sdf):
        kw = {**segments_to_wire(nseg), **env_overrides}
        if args.timestep:
            kw["timestep_s"] = args.timestep
        t0 = time.perf_counter()
        env = make_env(tree, **{**kw, "sdf": sdf})
        _progress(f"{nseg}-segment env (sdf={sdf}) built in {time.perf_counter() - t0:.1f} s")
        return env

    if args.stages:
        rows = []
        for sdf_mode in args.sdf.split(","):
            env = env_for(segments[0], sdf_mode)
            prof = stage_profile(env, batches[0])
            rows.append({**head, **_record(env, batches[0]), "seconds_per_call": prof})
            print(json.dumps(rows[-1]), flush=True)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"env_stages_{device_slug(name)}.json").write_text(json.dumps(rows, indent=1))
        return rows

    if args.trace:
        recs, text = [], []
        for sdf_mode in args.sdf.split(","):
            env = env_for(segments[0], sdf_mode)
            prof = trace_profile(env, batches[0], args.steps)
            recs.append({**head, **_record(env, batches[0]), "steps_per_call": args.steps,
                         "env_steps_per_s": batches[0] * args.steps / (prof.wall_us * 1e-6),
                         "kernels_per_physics_step": prof.kernels_per_call / (args.steps * env.substeps),
                         **prof.to_json()})
            print(json.dumps({k: v for k, v in recs[-1].items() if k != "top_ops"}), flush=True)
            text.append(kernel_profile.markdown(
                prof, f"Kernels of the environment rollout on {name}: {batches[0]} envs x {args.steps} control "
                      f"steps, {env.wire.n_segments}-segment wire, {env.substeps} substeps, sdf={sdf_mode}"))
        out.mkdir(parents=True, exist_ok=True)
        stem = f"env_trace_{device_slug(name)}" + (f"_{args.tag}" if args.tag else "")
        (out / f"{stem}.json").write_text(json.dumps(recs, indent=1))
        (out / f"{stem}.md").write_text(f"jax {jax.__version__}\n\n" + "\n".join(text))
        print(f"wrote {out / stem}.json and .md")
        return recs

    if args.stress_env_steps:
        env = env_for(segments[0], args.sdf.split(",")[0])
        rec = {**head, **stress(env, batches[0], args.stress_env_steps, args.stress_chunk)}
        print(json.dumps(rec), flush=True)
        records.append(rec)
        path = write(records, out, name, args.tag or "stress", args.stress_chunk)
        print(f"wrote {path} and .md")
        return records

    for sdf_mode in args.sdf.split(","):
        for nseg in segments:
            env = env_for(nseg, sdf_mode)
            for batch in batches:
                if args.budget_s and time.perf_counter() - start > args.budget_s:
                    print(f"budget of {args.budget_s:.0f} s spent: skipping sdf={sdf_mode} segments={nseg} "
                          f"batch={batch}", flush=True)
                    continue
                rec = {**head, **bench_one(env, batch, args.steps, args.repeats)}
                records.append(rec)
                print(json.dumps(rec), flush=True)
                path = write(records, out, name, args.tag, args.steps)
    print(f"wrote {path} and .md")
    return records


if __name__ == "__main__":
    main()
