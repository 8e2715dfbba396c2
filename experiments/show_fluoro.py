"""Write a PNG strip of synthetic fluoroscopy frames with the true and the detected guidewire tip.

By default the frames follow a synthetic wire advancing along the centreline path to a target
(`perception.wire_shapes`, one shape whose inserted length grows). With `--env`, they come from a
short rollout of the navigation environment with random (mostly forward) actions, rendered from the
simulated wire polyline (`env.physics.readout(...).points_mm`).

    python experiments/show_fluoro.py                                  # synthetic advance, default arch
    python experiments/show_fluoro.py --detector results/tip_detector/quick --target lcca
    python experiments/show_fluoro.py --env --frames 6 --steps-between 3

With `--eval-envs N` it instead measures the detector inside the image-observation environment
(`endojax.env.image_obs`, `tip="detector"`): N environments, `--eval-steps` random-action steps with
auto-reset, the detection on every rendered frame against the simulated tip
(`info["tip_state"][:2]`), and writes benchmarks/tip_detector_env_<device>.json/.md (`--record`):

    python experiments/show_fluoro.py --detector results/tip_detector/cpu128 --eval-envs 16 --eval-steps 30

The true tip is a green circle, the detection a red cross (solid when its confidence is at least
`--threshold`, faint otherwise), with the error in mm. Without a trained detector (`--detector`
directory from experiments/train_tip_detector.py; default results/tip_detector/quick if present)
only the true tip is drawn.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from endojax.anatomy import projection  # noqa: E402
from endojax.anatomy.arch import ARCH_TYPES, ArchConfig, make_arch  # noqa: E402
from endojax.perception import detector as det  # noqa: E402
from endojax.perception import fluoro, wire_shapes  # noqa: E402


def synthetic_wires(tree, target: int, n: int, key) -> np.ndarray:
    """(n, P, 3) one synthetic wire shape advancing from 15 mm to the end of the target path."""
    lengths = np.linspace(15.0, float(tree.target_path_len_mm[target]), n)
    cfg = wire_shapes.WireShapeConfig(hidden_fraction=0.0)
    fn = jax.jit(jax.vmap(lambda s: wire_shapes.sample_wire(tree, target, key, cfg, insert_mm=s)))
    return np.asarray(fn(jnp.asarray(lengths, jnp.float32)))


def env_wires(tree, target_name: str, n: int, steps_between: int, seed: int):
    """(n, n_seg+1, 3) wire polylines from a random-policy rollout, and the env's C-arm rotation."""
    try:
        from endojax.env.navigation import make_env
    except ImportError as e:  # the environment is optional for this figure
        raise SystemExit(f"--env needs endojax.env.navigation ({e}); run without --env for the synthetic advance")
    env = make_env(tree, targets=(target_name,))
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    readout = jax.jit(lambda data: env.physics.readout(env.physics.model, data).points_mm)
    state = reset(jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(np.asarray(readout(state.pipeline_state)))
        for _ in range(steps_between):
            a = rng.uniform(-1.0, 1.0, 2)
            a[0] = abs(a[0]) * 0.8 + 0.2  # mostly forward, as in bench_env
            state = step(state, jnp.asarray(a, jnp.float32))
    return np.stack(out), env.rot


def eval_env(args, tree) -> dict:
    """Detection error [mm] on frames of the image-observation env (random actions, auto-reset)."""
    import json
    import time

    from endojax.env import image_obs
    from experiments_common import device_name, device_slug

    t0 = time.time()
    params, dconf = det.load_detector(args.detector)
    n_tip = max(2, round(0.4 * args.segments))
    env = image_obs.make_env(tree, observation="image", detector=(params, dconf),
                             image=image_obs.ImageObsConfig(fluoro=dconf.fluoro, tip="detector",
                                                            conf_threshold=args.threshold),
                             targets=(args.target,), n_body=args.segments - n_tip, n_tip=n_tip)
    n = args.eval_envs
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(args.wire_seed), n))
    rng = np.random.default_rng(args.wire_seed)
    rows = []  # (raw error, tracked error, confidence, true tip in view) per env and frame
    for t in range(args.eval_steps + 1):
        true_uv = np.asarray(state.info["tip_state"][:, :2])
        vis = np.asarray(fluoro.in_frame(fluoro.uv_to_pixel(jnp.asarray(true_uv), dconf.fluoro), dconf.fluoro))
        raw = np.linalg.norm(np.asarray(state.info["tip_detect_uv"]) - true_uv, axis=-1)
        tracked = np.linalg.norm(np.asarray(state.info["tip_track_uv"]) - true_uv, axis=-1)
        rows.append(np.stack([raw, tracked, np.asarray(state.info["tip_confidence"]), vis], -1))
        if t == args.eval_steps:
            break
        a = rng.uniform(-1.0, 1.0, (n, 2))
        a[:, 0] = np.abs(a[:, 0]) * 0.8 + 0.2  # mostly forward, as in bench_env
        nxt = step(state, jnp.asarray(a, jnp.float32))
        done = np.asarray(nxt.done) > 0.5
        if done.any():
            fresh = reset(jax.random.split(jax.random.PRNGKey(args.wire_seed + 1000 + t), n))
            nxt = jax.tree_util.tree_map(
                lambda f, x: jnp.where(jnp.asarray(done).reshape((-1,) + (1,) * (x.ndim - 1)), f, x), fresh, nxt)
        state = nxt
    r = np.concatenate(rows)
    vis = r[:, 3] > 0.5
    raw, tracked, conf = r[vis, 0], r[vis, 1], r[vis, 2]
    dev = device_name()
    rec = {
        "benchmark": "tip_detector_env", "device": dev, "jax": jax.__version__,
        "command": "python experiments/show_fluoro.py " + " ".join(args.argv),
        "detector": args.detector, "anatomy": tree.name, "target": args.target, "wire_segments": env.env.wire.n_segments,
        "envs": n, "steps": args.eval_steps, "frames": int(len(r)), "visible_frames": int(vis.sum()),
        "frame_px": list(dconf.fluoro.shape), "pixel_mm": dconf.fluoro.pixel_mm, "threshold": args.threshold,
        "median_error_mm": float(np.median(raw)), "mean_error_mm": float(np.mean(raw)),
        "p90_error_mm": float(np.percentile(raw, 90)), "within_1mm": float(np.mean(raw < 1.0)),
        "accepted_fraction": float(np.mean(conf >= args.threshold)),
        "median_tracked_error_mm": float(np.median(tracked)), "p90_tracked_error_mm": float(np.percentile(tracked, 90)),
        "wall_s": time.time() - t0,
    }
    out = Path(args.record)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"tip_detector_env_{device_slug(dev)}"
    stem.with_suffix(".json").write_text(json.dumps(rec, indent=2))
    md = [f"# Tip detector in the image-observation env on {dev}", "", f"`{rec['command']}` (jax {rec['jax']}).", "",
          f"Detector `{rec['detector']}` on {rec['frame_px'][0]} x {rec['frame_px'][1]} frames ({rec['pixel_mm']:.2f} mm/px) "
          f"rendered by `env.image_obs` from the simulated wire ({rec['wire_segments']} segments) in {rec['anatomy']} "
          f"(type {args.type}, seed {args.seed}, target {rec['target']}), {n} environments x {args.eval_steps} "
          "random-action steps (mostly forward) with auto-reset; error against the simulated tip `info['tip_state'][:2]`.", "",
          "| visible frames | median error (mm) | mean (mm) | p90 (mm) | within 1 mm | accepted (conf >= "
          f"{args.threshold}) | median after tracking (mm) | p90 after tracking (mm) |", "|---|---|---|---|---|---|---|---|",
          f"| {rec['visible_frames']} / {rec['frames']} | {rec['median_error_mm']:.2f} | {rec['mean_error_mm']:.2f} | "
          f"{rec['p90_error_mm']:.2f} | {100 * rec['within_1mm']:.0f}% | {100 * rec['accepted_fraction']:.0f}% | "
          f"{rec['median_tracked_error_mm']:.2f} | {rec['p90_tracked_error_mm']:.2f} |", ""]
    stem.with_suffix(".md").write_text("\n".join(md))
    print(json.dumps(rec, indent=1))
    print(f"wrote {stem}.json and {stem}.md")
    return rec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--type", default="I", choices=ARCH_TYPES)
    ap.add_argument("--seed", type=int, default=0, help="arch seed")
    ap.add_argument("--target", default="lcca")
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--px", type=int, default=128, help="frame size without a detector (else the detector's)")
    ap.add_argument("--lao-deg", type=float, default=0.0)
    ap.add_argument("--cran-deg", type=float, default=0.0)
    ap.add_argument("--detector", default=None, help="directory with a trained detector")
    ap.add_argument("--threshold", type=float, default=0.5)
    ap.add_argument("--env", action="store_true", help="frames from a navigation-env rollout")
    ap.add_argument("--steps-between", type=int, default=4, help="env steps between frames (--env)")
    ap.add_argument("--wire-seed", type=int, default=1)
    ap.add_argument("--out", default="results/show_fluoro/strip.png")
    ap.add_argument("--eval-envs", type=int, default=0, help="measure the detector in N image-obs envs instead")
    ap.add_argument("--eval-steps", type=int, default=30, help="random-action steps per env (--eval-envs)")
    ap.add_argument("--segments", type=int, default=10, help="wire segments (--eval-envs; the default env has 20)")
    ap.add_argument("--record", default="benchmarks/", help="where --eval-envs writes its record")
    args = ap.parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else list(argv)

    tree = make_arch(ArchConfig(arch_type=args.type, seed=args.seed))
    if args.eval_envs:
        if not args.detector:
            raise SystemExit("--eval-envs needs --detector DIR (experiments/train_tip_detector.py)")
        return eval_env(args, tree)
    target = tree.target_index(args.target)
    det_dir = args.detector or ("results/tip_detector/quick" if Path("results/tip_detector/quick").exists() else None)
    params = dconf = None
    if det_dir:
        params, dconf = det.load_detector(det_dir)
        fconf = dconf.fluoro
    else:
        fconf = fluoro.FluoroConfig(height_px=args.px, width_px=args.px)

    if args.env:
        wires, rot = env_wires(tree, args.target, args.frames, args.steps_between, args.wire_seed)
        source = "navigation env, random actions"
    else:
        rot = projection.rotation(math.radians(args.lao_deg), math.radians(args.cran_deg))
        wires = synthetic_wires(tree, target, args.frames, jax.random.PRNGKey(args.wire_seed))
        source = "synthetic wire advance"
    lumen = jax.jit(lambda t: fluoro.lumen_path_length(t, rot, fconf))(tree)
    keys = jax.random.split(jax.random.PRNGKey(args.wire_seed + 100), len(wires))
    frames = jax.jit(jax.vmap(lambda w, k: fluoro.render_with_lumen(lumen, w, rot, fconf, k)))(jnp.asarray(wires), keys)
    true_px = np.asarray(fluoro.pixel_of(jnp.asarray(wires[:, -1]), rot, fconf))
    if params is not None:
        pred_px, conf = jax.jit(lambda f: det.detect_pixels(params, f, dconf))(frames)
        pred_px, conf = np.asarray(pred_px), np.asarray(conf)

    n = len(wires)
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n, 2.9))
    axes = np.atleast_1d(axes)
    for i, ax in enumerate(axes):
        ax.imshow(np.asarray(frames[i]), cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
        ax.plot(*true_px[i], "o", mfc="none", mec="lime", ms=9, mew=1.5)
        title = f"frame {i}"
        if params is not None:
            ok = conf[i] >= args.threshold
            ax.plot(*pred_px[i], "x", color="red", ms=8, mew=2.0, alpha=1.0 if ok else 0.35)
            err = np.linalg.norm(pred_px[i] - true_px[i]) * fconf.pixel_mm
            title = f"err {err:.1f} mm, conf {conf[i]:.2f}"
        ax.set_title(title, fontsize=8)
        ax.set_xticks([]), ax.set_yticks([])
    det_note = f"detector {det_dir}" if params is not None else "no detector (true tip only)"
    fig.suptitle(f"{tree.name}, target {args.target}: {source}; {fconf.height_px}x{fconf.width_px} px at "
                 f"{fconf.pixel_mm:.2f} mm/px; green: true tip, red: detected ({det_note})", fontsize=8)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
