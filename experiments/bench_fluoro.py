"""Benchmark batched synthetic fluoroscopy (and tip detection) against the batch size.

Modes, each one jitted call over a batch of environments (every environment has its own anatomy
from a bank, wire polyline and PRNG key):

* `cached`: `render_with_lumen` with the lumen gathered from a precomputed `lumen_bank` -- what an
  environment with a fixed C-arm view pays per control step;
* `full`: `render`, recomputing each environment's lumen (a per-environment C-arm view);
* `wire`: the wire line integral alone;
* `detect`: the tip detector (random weights, `--channels`) on a batch of frames;
* `lumen_bank`: precomputing the lumen maps of the bank (once per bank and view; per anatomy).
* `obs`: what `env.image_obs.ImageObservationWrapper` adds to a step, on real batched env states
  (default arch, a wire of `--env-segments`): the wire polyline from the physics state
  (forward kinematics) and the cached-lumen render;
* `env`: `NavigationEnv.step` alone (vmapped, one jitted call, random actions) with the same wire:
  the reference for "render cost < 10% of the environment step".

The render fractions: every render mode is divided by the `env` step measured here at the same
batch (`% of env step`), and, if given, by an env step time from another benchmark (`--env-step-ms`,
e.g. the 20-segment default wire from experiments/bench_env.py; else benchmarks/env_<device>.json if
it exists). A short `--env-segments` wire keeps the MJX compile short and makes the fraction an upper
bound: the physics step gets dearer with every segment, the render (21-point wire in `cached`) not.

    python experiments/bench_fluoro.py --out benchmarks/                              # CPU defaults
    python experiments/bench_fluoro.py --batches 4096 --px 128,64 --modes cached,wire,detect,obs,env \
        --env-segments 4 --out benchmarks/                                            # GPU, render vs env step
    python experiments/bench_fluoro.py --batches 4096 --modes full --full-max-batch 4096   # try full at 4096

Writes benchmarks/fluoro_<device>.json (one record per mode and batch: device, mode, batch, px,
compile_s, call_s, frames_per_s, peak_memory_bytes, fractions) and benchmarks/fluoro_<device>.md,
rewritten after every record (a run cut short keeps what it measured).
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

from endojax.anatomy import projection, vessel
from endojax.anatomy.arch import make_bank, random_configs
from endojax.perception import detector as det
from endojax.perception import fluoro, wire_shapes
from experiments_common import device_name, device_slug  # (the script's folder is on sys.path)

RENDER_MODES = ("cached", "full", "wire", "obs")


def peak_memory_bytes() -> int:
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        return int(stats["peak_bytes_in_use"])
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # CPU: process peak RSS


def time_call(fn, args, reps: int) -> tuple[float, float]:
    """(compile_s, median call_s) of a jitted fn."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times))


def env_step_s(bench_dir: Path, device: str, batch: int) -> float | None:
    """Seconds per control step of the environment at `batch` from bench_env's JSON, if present."""
    path = bench_dir / f"env_{device_slug(device)}.json"
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
        recs = data if isinstance(data, list) else data.get("records", data.get("results", []))
        best = [r for r in recs if int(r.get("batch", -1)) == batch and "env_steps_per_s" in r]
        # The default environment first: analytic SDF, 20-segment wire.
        best.sort(key=lambda r: (r.get("sdf") != "analytic", r.get("n_segments") != 20))
        return batch / float(best[0]["env_steps_per_s"]) if best else None
    except (ValueError, KeyError, TypeError, IndexError):
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="16,64", help="comma-separated batch sizes (GPU: 256,1024,4096)")
    ap.add_argument("--px", default="128", help="frame sizes, comma-separated (e.g. 128,64)")
    ap.add_argument("--anatomies", type=int, default=8, help="anatomies in the bank")
    ap.add_argument("--wire-points", type=int, default=21, help="polyline points (the default wire has 21)")
    ap.add_argument("--modes", default="cached,full,wire,detect")
    ap.add_argument("--full-max-batch", type=int, default=None,
                    help="skip `full` above this batch (default: 16 on CPU, 1024 on GPU)")
    ap.add_argument("--channels", default="16,32,64,64", help="detector trunk widths for `detect`")
    ap.add_argument("--env-segments", type=int, default=4,
                    help="wire segments of the env in modes obs and env (the default env has 20; fewer "
                         "compile faster and make the env step cheaper, so the render fraction an upper bound)")
    ap.add_argument("--env-step-ms", default="",
                    help="env step times from another benchmark, 'batch:ms,...' (e.g. 4096:30.6 for the "
                         "20-segment wire), for an extra fraction column")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/")
    args = ap.parse_args(argv)
    args.argv = " ".join(sys.argv[1:] if argv is None else argv)
    batches = [int(b) for b in args.batches.split(",")]
    external = {int(b): float(ms) / 1e3 for b, ms in (x.split(":") for x in args.env_step_ms.split(",") if x)}
    if args.full_max_batch is None:
        args.full_max_batch = 16 if jax.devices()[0].platform == "cpu" else 1024
    modes = args.modes.split(",")
    dev = device_name()
    pxs = [int(x) for x in str(args.px).split(",")]
    rot = projection.rotation(0.0, 0.0)
    bank = make_bank(random_configs(args.anatomies, seed=0))
    n_body = max(2, args.wire_points - 7)
    wconf = wire_shapes.WireShapeConfig(n_body=n_body, n_hook=args.wire_points - 1 - n_body)
    channels = tuple(int(c) for c in args.channels.split(","))

    records = []
    per_px = {}  # px -> (FluoroConfig, lumen maps of the bank, detector config, detector params)
    for px in pxs:
        cfg = fluoro.FluoroConfig(height_px=px, width_px=px)
        lumen_fn = jax.jit(lambda b, cfg=cfg: fluoro.lumen_bank(b, rot, cfg))
        c_s, call_s = time_call(lumen_fn, (bank,), max(1, args.reps // 2))
        records.append({"device": dev, "mode": "lumen_bank", "batch": args.anatomies, "px": px,
                        "compile_s": c_s, "call_s": call_s, "per_anatomy_s": call_s / args.anatomies,
                        "peak_memory_bytes": peak_memory_bytes()})
        print(f"[lumen_bank] {px} px, {args.anatomies} anatomies: {call_s:.3f} s "
              f"({call_s / args.anatomies * 1e3:.1f} ms each)")
        dconf = det.DetectorConfig(channels=channels, fluoro=cfg)
        per_px[px] = (cfg, lumen_fn(bank), dconf, det.init_params(dconf, jax.random.PRNGKey(0)))

    env = None
    wrappers = {}
    if {"obs", "env"} & set(modes):
        from endojax.anatomy.arch import default_arch
        from endojax.env import image_obs
        from endojax.env.navigation import make_env

        n_tip = max(2, round(0.4 * args.env_segments))
        env = make_env(default_arch(), n_body=args.env_segments - n_tip, n_tip=n_tip)
        wrappers = {px: image_obs.ImageObservationWrapper(env, image_obs.ImageObsConfig(fluoro=per_px[px][0]))
                    for px in pxs}
    env_info = ({"env_segments": env.wire.n_segments, "env_substeps": env.substeps} if env is not None else {})
    out = Path(args.out)

    for b in batches:
        key = jax.random.PRNGKey(b)
        k_a, k_w, k_r = jax.random.split(key, 3)
        idx = jax.random.randint(k_a, (b,), 0, args.anatomies)
        wires = jax.jit(jax.vmap(lambda i, k: wire_shapes.sample_wire(vessel.index_tree(bank, i), 3, k, wconf)))(
            idx, jax.random.split(k_w, b))
        keys = jax.random.split(k_r, b)
        states = actions = None
        if env is not None:
            t0 = time.perf_counter()
            # (the render reads the physics state, anatomy and texture key, not the frame size: one reset serves all)
            states = jax.block_until_ready(jax.jit(jax.vmap(wrappers[pxs[0]].reset))(jax.random.split(k_a, b)))
            print(f"[env] batch {b}: reset (with render) compiled and run in {time.perf_counter() - t0:.1f} s", flush=True)
            actions = jax.random.uniform(k_w, (b, 2), minval=-1.0, maxval=1.0)
        jobs = []  # (mode, px, thunk -> (jitted fn, args)); the env step last: its compile is the longest
        for px in pxs:
            cfg, lumens, dconf, det_params = per_px[px]
            fns = {
                "cached": lambda cfg=cfg, lumens=lumens: (
                    jax.jit(jax.vmap(lambda i, w, k: fluoro.render_with_lumen(lumens[i], w, rot, cfg, k))),
                    (idx, wires, keys)),
                "full": lambda cfg=cfg: (
                    jax.jit(jax.vmap(lambda i, w, k: fluoro.render(vessel.index_tree(bank, i), w, rot, cfg, k))),
                    (idx, wires, keys)),
                "wire": lambda cfg=cfg: (jax.jit(jax.vmap(lambda w: fluoro.wire_path_length(w, rot, cfg))), (wires,)),
                "detect": lambda cfg=cfg, dconf=dconf, det_params=det_params: (
                    jax.jit(lambda im: det.detect(det_params, im, dconf)), (jnp.zeros((b,) + cfg.shape, jnp.float32),)),
            }
            if env is not None:
                fns["obs"] = lambda px=px: (jax.jit(jax.vmap(wrappers[px].render)), (states, keys))
            for mode in modes:
                if mode == "env":
                    continue
                if mode not in fns:
                    raise SystemExit(f"unknown mode {mode!r}; choose from {sorted(fns) + ['env']}")
                if mode == "full" and b > args.full_max_batch:
                    print(f"[{mode}] batch {b}: skipped (> --full-max-batch {args.full_max_batch})")
                    continue
                jobs.append((mode, px, fns[mode]))
        if "env" in modes:
            jobs.append(("env", None, lambda: (jax.jit(jax.vmap(env.step)), (states, actions))))
        for mode, px, thunk in jobs:
            fn, fargs = thunk()
            rec = {"device": dev, "mode": mode, "batch": b, "px": px,
                   "wire_points": (env.wire.n_segments + 1) if mode in ("obs", "env") else args.wire_points,
                   **(env_info if mode in ("obs", "env") else {})}
            try:
                c_s, call_s = time_call(fn, fargs, args.reps)
                rec.update(compile_s=c_s, call_s=call_s, frames_per_s=b / call_s, peak_memory_bytes=peak_memory_bytes())
                print(f"[{mode}] batch {b}" + (f", {px} px" if px else "") +
                      f": {call_s * 1e3:.2f} ms/call, {b / call_s:.0f} per s (compile {c_s:.1f} s)", flush=True)
            except Exception as e:  # noqa: BLE001 - an out-of-memory batch is a result, not a crash
                rec["error"] = f"{type(e).__name__}: {str(e)[:300]}"
                print(f"[{mode}] batch {b}: {rec['error']}")
            records.append(rec)
            write(out, dev, args, records, external)
    write(out, dev, args, records, external, final=True)


def fractions(records: list, external: dict, out: Path, dev: str) -> None:
    """Adds to every render/detect record its cost as a fraction of the env step at its batch."""
    measured = {r["batch"]: r["call_s"] for r in records if r["mode"] == "env" and "call_s" in r}
    for r in records:
        if r["mode"] in ("lumen_bank", "env") or "call_s" not in r:
            continue
        if r["batch"] in measured:
            r["env_step_s"] = measured[r["batch"]]
            r["fraction_of_env_step"] = r["call_s"] / measured[r["batch"]]
        ref = external.get(r["batch"]) or env_step_s(out, dev, r["batch"])
        if ref:
            r["external_env_step_s"] = ref
            r["fraction_of_external_env_step"] = r["call_s"] / ref


def write(out: Path, dev: str, args, records: list, external: dict, final: bool = False) -> None:
    fractions(records, external, out, dev)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"fluoro_{device_slug(dev)}"
    stem.with_suffix(".json").write_text(json.dumps({"device": dev, "jax": jax.__version__, "px": args.px,
                                                     "anatomies": args.anatomies, "argv": args.argv,
                                                     "records": records}, indent=2))
    env_rec = next((r for r in records if r["mode"] == "env"), None)
    md = [f"# Synthetic fluoroscopy on {dev}", "",
          f"`python experiments/bench_fluoro.py {args.argv}` (jax {jax.__version__}); "
          f"square frames of {args.px} px, {args.wire_points}-point wires in cached/full/wire (the default "
          f"20-segment env wire), a bank of {args.anatomies} arches"
          + (f"; obs and env: the default arch with a {env_rec['env_segments']}-segment wire, "
             f"{env_rec['env_substeps']} physics substeps per env step" if env_rec else "") + ".", "",
          "| mode | px | batch | ms / call | per s | compile (s) | % of env step (here) | % of env step (given) |",
          "|---|---|---|---|---|---|---|---|"]
    for r in records:
        if r["mode"] == "lumen_bank":
            continue
        if "error" in r:
            md.append(f"| {r['mode']} | {r['px'] or '-'} | {r['batch']} | {r['error'][:60]} | | | | |")
            continue
        frac = f"{100 * r['fraction_of_env_step']:.1f}" if "fraction_of_env_step" in r else "n/a"
        ext = (f"{100 * r['fraction_of_external_env_step']:.1f} (of {1e3 * r['external_env_step_s']:.1f} ms)"
               if "fraction_of_external_env_step" in r else "n/a")
        md.append(f"| {r['mode']} | {r['px'] or '-'} | {r['batch']} | {r['call_s'] * 1e3:.2f} | {r['frames_per_s']:.0f} | "
                  f"{r['compile_s']:.1f} | {frac} | {ext} |")
    lbs = ", ".join(f"{r['per_anatomy_s'] * 1e3:.1f} ms at {r['px']} px" for r in records if r["mode"] == "lumen_bank")
    md += ["", f"Lumen maps (once per bank and C-arm view), per anatomy: {lbs}.", "",
           "`cached`: a frame from a precomputed lumen (the per-step render); `obs`: what the image-observation "
           "wrapper adds to an env step (wire polyline from the physics state + render); `env`: "
           "`NavigationEnv.step` alone; `detect`: the tip detector (random weights).", ""]
    stem.with_suffix(".md").write_text("\n".join(md))
    if final:
        print(f"wrote {stem}.json and {stem}.md")


if __name__ == "__main__":
    main()
