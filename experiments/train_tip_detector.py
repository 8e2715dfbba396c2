"""Train the guidewire-tip detector on synthetic fluoroscopy and report its error on held-out anatomies.

Frames are rendered on the fly inside the jitted training step: random generated arches (a training
bank), random targets, random wire shapes along the centreline paths with a J hook
(`perception.wire_shapes`), rendered with the anatomy's cached lumen (`fluoro.lumen_bank`). The
evaluation uses a second bank of arches whose generator seeds never occur in training.

    python experiments/train_tip_detector.py --quick --out benchmarks/     # CPU, 64 x 64, minutes
    python experiments/train_tip_detector.py --full --out benchmarks/      # GPU, 128 x 128

Writes benchmarks/tip_detector_<mode>_<device>.json and .md (median / mean / p90 error in mm on
held-out anatomies, confidence statistics, timing, hardware), and the parameters to
results/tip_detector/<mode>/ (`detector.load_detector` reads them back).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from endojax.anatomy import projection
from endojax.anatomy.arch import make_bank, random_configs
from endojax.perception import detector as det
from endojax.perception import fluoro
from endojax.perception.wire_shapes import WireShapeConfig
from experiments_common import device_name, device_slug  # (the script's folder is on sys.path)

PRESETS = {
    # CPU demo: low resolution, few anatomies and steps.
    "quick": dict(px=64, train_anatomies=24, test_anatomies=8, steps=1000, batch=32, channels="8,16,32,32",
                  lr=3e-3, eval_frames=512, log_every=50),
    # GPU target run: the 128 x 128 frames (sized to finish well within 10 minutes on one GPU).
    "full": dict(px=128, train_anatomies=100, test_anatomies=40, steps=8000, batch=64, channels="16,32,64,64",
                 lr=2e-3, eval_frames=4096, log_every=500),
}


def evaluate(params, dconf: det.DetectorConfig, bank, lumens, rot, wconf: WireShapeConfig, n_frames: int,
             key: jax.Array, batch: int = 256, threshold: float = 0.5) -> dict:
    """Error statistics [mm] of the detector on `n_frames` fresh frames of `bank`."""
    fc = dconf.fluoro

    @jax.jit
    def run(k):
        images, tip_px, visible = det.synthetic_batch(k, bank, lumens, rot, fc, wconf, batch)
        pred_px, conf = det.detect_pixels(params, images, dconf)
        return jnp.linalg.norm(pred_px - tip_px, axis=-1) * fc.pixel_mm, conf, visible

    errs, confs, vis = [], [], []
    for k in jax.random.split(key, max(1, n_frames // batch)):
        e, c, v = run(k)
        errs.append(np.asarray(e)), confs.append(np.asarray(c)), vis.append(np.asarray(v))
    err, conf, vis = np.concatenate(errs), np.concatenate(confs), np.concatenate(vis).astype(bool)
    ev = err[vis]
    accepted = vis & (conf >= threshold)
    return {
        "frames": int(len(err)),
        "visible_frames": int(vis.sum()),
        "median_error_mm": float(np.median(ev)),
        "mean_error_mm": float(np.mean(ev)),
        "p90_error_mm": float(np.percentile(ev, 90)),
        "within_1mm": float(np.mean(ev < 1.0)),
        "conf_error_mm": dconf.conf_error_px * fc.pixel_mm,
        "within_conf_error": float(np.mean(ev < dconf.conf_error_px * fc.pixel_mm)),
        "confidence_threshold": threshold,
        "accepted_fraction_of_visible": float(accepted.sum() / max(vis.sum(), 1)),
        "median_error_accepted_mm": float(np.median(err[accepted])) if accepted.any() else float("nan"),
        "false_accept_rate_hidden": float(np.mean(conf[~vis] >= threshold)) if (~vis).any() else float("nan"),
        "mean_conf_visible": float(conf[vis].mean()),
        "mean_conf_hidden": float(conf[~vis].mean()) if (~vis).any() else float("nan"),
    }


def write_markdown(r: dict, path: Path) -> None:
    """The markdown summary of one run record."""
    px_h, px_w = r["frame_px"]
    md = [
        f"# Tip detector ({r['mode']}) on {r['device']}",
        "",
        f"`{r['command']}` (jax {r['jax']}).",
        f"Frames {px_h} x {px_w} px at {r['pixel_mm']:.3f} mm/px (field of view {r['fov_mm']:.0f} mm), C-arm LAO "
        f"{r['carm_deg'][0]} deg / CRAN {r['carm_deg'][1]} deg; detector channels {tuple(r['channels'])} "
        f"({r['params']} parameters), {r['steps']} steps of batch {r['batch']}; {r['train_anatomies']} training "
        f"arches, {r['test_anatomies']} held-out arches (generator seeds disjoint).",
        "",
        "| frames from | visible frames | median error (mm) | mean (mm) | p90 (mm) | within 1 mm | "
        "accepted (conf >= 0.5) | median error accepted (mm) | false accepts, tip out of view |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in (("held-out arches", r["held_out"]), ("training arches (new wires)", r["training_anatomies"])):
        md.append(f"| {name} | {e['visible_frames']} | {e['median_error_mm']:.2f} | {e['mean_error_mm']:.2f} | "
                  f"{e['p90_error_mm']:.2f} | {100 * e['within_1mm']:.0f}% | "
                  f"{100 * e['accepted_fraction_of_visible']:.0f}% | {e['median_error_accepted_mm']:.2f} | "
                  f"{100 * e['false_accept_rate_hidden']:.0f}% |")
    md += ["", f"Setup (arches + lumen maps) {r['setup_s']:.1f} s, compile {r['compile_s']:.1f} s, training "
           f"{r['train_s']:.1f} s ({1e3 * r['step_s']:.0f} ms/step incl. rendering). Parameters: `{r['params_dir']}`.",
           ""]
    path.write_text("\n".join(md))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="CPU preset (default)")
    mode.add_argument("--full", action="store_true", help="GPU preset: 128 x 128, long training")
    ap.add_argument("--px", type=int, help="frame size (square)")
    ap.add_argument("--train-anatomies", type=int)
    ap.add_argument("--test-anatomies", type=int)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--batch", type=int)
    ap.add_argument("--channels", help="trunk widths, comma separated")
    ap.add_argument("--lr", type=float)
    ap.add_argument("--eval-frames", type=int)
    ap.add_argument("--log-every", type=int, help="steps between log lines")
    ap.add_argument("--lao-deg", type=float, default=0.0)
    ap.add_argument("--cran-deg", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0, help="training arches and training stream")
    ap.add_argument("--name", default=None, help="output name (default: the preset, with overrides: custom)")
    ap.add_argument("--out", default="benchmarks/")
    ap.add_argument("--params-out", default=None, help="default results/tip_detector/<mode>/")
    args = ap.parse_args(argv)
    preset = "full" if args.full else "quick"
    p = dict(PRESETS[preset])
    overridden = False
    for k in p:
        v = getattr(args, k, None)
        if v is not None:
            overridden |= v != p[k] and k != "log_every"
            p[k] = v
    mode_name = args.name or (f"{preset}-custom" if overridden else preset)
    command = "python experiments/train_tip_detector.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    channels = tuple(int(c) for c in str(p["channels"]).split(","))

    fconf = fluoro.FluoroConfig(height_px=p["px"], width_px=p["px"])
    dconf = det.DetectorConfig(channels=channels, learning_rate=p["lr"], fluoro=fconf)
    wconf = WireShapeConfig()
    rot = projection.rotation(np.radians(args.lao_deg), np.radians(args.cran_deg))

    train_cfgs = random_configs(p["train_anatomies"], seed=args.seed)
    test_cfgs = random_configs(p["test_anatomies"], seed=args.seed + 7919)
    shared = {c.seed for c in train_cfgs} & {c.seed for c in test_cfgs}
    if shared:
        raise SystemExit(f"held-out arches share generator seeds with training: {sorted(shared)}; change --seed")
    t0 = time.time()
    train_bank, test_bank = make_bank(train_cfgs), make_bank(test_cfgs)
    lumens_of = jax.jit(lambda b: fluoro.lumen_bank(b, rot, fconf))
    train_lumens = jax.block_until_ready(lumens_of(train_bank))
    test_lumens = jax.block_until_ready(lumens_of(test_bank))
    t_setup = time.time() - t0
    print(f"[setup] {len(train_cfgs)} train + {len(test_cfgs)} held-out arches, lumens at {fconf.shape}: {t_setup:.1f} s")

    schedule = optax.warmup_cosine_decay_schedule(0.0, p["lr"], min(200, p["steps"] // 10), p["steps"],
                                                  end_value=0.05 * p["lr"])
    state = det.make_train_state(dconf, jax.random.PRNGKey(args.seed), tx=optax.adam(schedule))
    n_params = int(sum(x.size for x in jax.tree_util.tree_leaves(state.params)))

    # One jitted step per Python iteration: XLA:CPU runs convolutions inside a lax.scan body about 20x
    # slower than at top level, and on a GPU the dispatch cost is negligible next to the step.
    @jax.jit
    def train(state, key):
        images, tip_px, visible = det.synthetic_batch(key, train_bank, train_lumens, rot, fconf, wconf, p["batch"])
        return det.train_step(state, images, tip_px, visible, dconf)

    key = jax.random.PRNGKey(args.seed + 1)
    history, window = [], []
    tc = time.time()
    state, m = train(state, jax.random.fold_in(key, 0))
    jax.block_until_ready(m)
    t_compile = time.time() - tc
    t_train0 = time.time()
    for step in range(1, p["steps"]):
        state, m = train(state, jax.random.fold_in(key, step))
        window.append(m)
        if (step + 1) % p["log_every"] == 0 or step + 1 == p["steps"]:
            mean = {k_: float(np.mean([float(w[k_]) for w in window])) for k_ in m}
            window = []
            history.append({"step": step + 1, **mean})
            print(f"[train] step {step + 1:6d}  loss {mean['loss']:.3f}  median err "
                  f"{mean['err_px_median'] * fconf.pixel_mm:.2f} mm  conf loss {mean['loss_conf']:.3f}  "
                  f"({time.time() - t_train0:.0f} s)", flush=True)
    jax.block_until_ready(state.params)
    t_train = time.time() - t_train0
    step_s = t_train / max(p["steps"] - 1, 1)

    held_out = evaluate(state.params, dconf, test_bank, test_lumens, rot, wconf, p["eval_frames"], jax.random.PRNGKey(10_000))
    seen = evaluate(state.params, dconf, train_bank, train_lumens, rot, wconf, p["eval_frames"], jax.random.PRNGKey(20_000))
    print(f"[eval] held-out anatomies: median {held_out['median_error_mm']:.2f} mm, p90 {held_out['p90_error_mm']:.2f} mm; "
          f"training anatomies (fresh frames): median {seen['median_error_mm']:.2f} mm")

    params_dir = Path(args.params_out or f"results/tip_detector/{mode_name}")
    det.save_detector(params_dir, state.params, dconf)
    dev = device_name()
    record = {
        "benchmark": "tip_detector", "mode": mode_name, "preset": preset, "command": command,
        "device": dev, "jax": jax.__version__,
        "frame_px": list(fconf.shape), "pixel_mm": fconf.pixel_mm, "fov_mm": fconf.fov_mm,
        "carm_deg": [args.lao_deg, args.cran_deg], "channels": list(channels), "params": n_params,
        "steps": p["steps"], "batch": p["batch"], "lr": p["lr"],
        "train_anatomies": len(train_cfgs), "test_anatomies": len(test_cfgs), "seed": args.seed,
        "train_arch_seeds": [c.seed for c in train_cfgs], "test_arch_seeds": [c.seed for c in test_cfgs],
        "setup_s": t_setup, "compile_s": t_compile, "train_s": t_train, "step_s": step_s,
        "held_out": held_out, "training_anatomies": seen,
        "fluoro_config": dataclasses.asdict(fconf), "wire_config": dataclasses.asdict(wconf),
        "params_dir": str(params_dir), "history": history,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"tip_detector_{mode_name}_{device_slug(dev)}"
    stem.with_suffix(".json").write_text(json.dumps(record, indent=2))
    write_markdown(record, stem.with_suffix(".md"))
    print(f"wrote {stem}.json, {stem}.md and {params_dir}/")
    return record


if __name__ == "__main__":
    main()
