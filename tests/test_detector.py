"""Tip detector, tracking rule, image encoder, synthetic wire shapes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.anatomy import projection, vessel
from endojax.anatomy.arch import default_arch
from endojax.perception import detector as det
from endojax.perception import fluoro, wire_shapes

TINY_FLUORO = fluoro.FluoroConfig(height_px=32, width_px=32, wire_mu_per_mm=6.0)  # 5.6 mm/px: a bolder wire
TINY = det.DetectorConfig(channels=(8, 16, 32), fluoro=TINY_FLUORO, learning_rate=3e-3)


@pytest.fixture(scope="module")
def arch_bank():
    tree = default_arch()
    return tree, vessel.stack_trees([tree])


def test_track_keeps_last_valid_position_below_threshold():
    prev = jnp.array([1.0, 2.0])
    det_pos = jnp.array([5.0, -3.0])
    # Confident: the detection is taken.
    pos, valid = det.track(prev, True, det_pos, 0.9, 0.5)
    np.testing.assert_allclose(pos, det_pos)
    assert bool(valid)
    # Unsure: the last valid position is kept, and it stays valid.
    pos, valid = det.track(prev, True, det_pos, 0.2, 0.5)
    np.testing.assert_allclose(pos, prev)
    assert bool(valid)
    # No valid position yet: the (unsure) detection is the best guess, still not valid.
    pos, valid = det.track(prev, False, det_pos, 0.2, 0.5)
    np.testing.assert_allclose(pos, det_pos)
    assert not bool(valid)
    # A sequence under lax.scan: low-confidence frames hold the last confident detection.
    dets = jnp.arange(6, dtype=jnp.float32)[:, None] * jnp.ones((6, 2))
    confs = jnp.array([0.9, 0.1, 0.1, 0.8, 0.05, 0.7])

    def step(carry, x):
        pos, valid = det.track(*carry, *x, 0.5)
        return (pos, valid), pos

    _, out = jax.lax.scan(step, (jnp.zeros(2), jnp.array(False)), (dets, confs))
    np.testing.assert_allclose(out[:, 0], [0.0, 0.0, 0.0, 3.0, 3.0, 5.0])
    # Batched over environments.
    pos, valid = det.track(jnp.zeros((3, 2)), jnp.array([True, True, False]), jnp.ones((3, 2)),
                           jnp.array([0.6, 0.4, 0.4]), 0.5)
    np.testing.assert_allclose(pos[:, 0], [1.0, 0.0, 1.0])
    np.testing.assert_array_equal(valid, [True, True, False])


def test_synthetic_wire_lies_in_the_lumen_and_advances(arch_bank):
    tree, _ = arch_bank
    cfg = wire_shapes.WireShapeConfig(hidden_fraction=0.0)
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    wires = jax.jit(jax.vmap(lambda k, t: wire_shapes.sample_wire(tree, t, k, cfg)))(keys, jnp.arange(16) % 5)
    assert wires.shape == (16, cfg.n_points, 3) and np.isfinite(np.asarray(wires)).all()
    body = wires[:, :cfg.n_body + 1]
    inserted = jnp.sum((body - tree.insertion_point_mm) * tree.insertion_dir, axis=-1)
    d = vessel.sdf(tree, body)
    # The part past the insertion point stays inside the lumen (the proximal part is in the introducer).
    assert float(jnp.max(jnp.where(inserted > 0, d, -1.0))) < 0.0
    # A straight tip without lateral offset ends on the centreline path at the requested arc length.
    straight = wire_shapes.WireShapeConfig(hook_angle_rad=(0.0, 0.0), lateral_fraction=0.0)
    tips = jax.jit(jax.vmap(lambda s: wire_shapes.sample_wire(tree, 3, jax.random.PRNGKey(1), straight,
                                                               insert_mm=s)[-1]))(jnp.array([20.0, 60.0, 100.0]))
    for s, tip in zip((20.0, 60.0, 100.0), tips):
        path = tree.target_path_mm[3]
        arc = np.linspace(0.0, float(tree.target_path_len_mm[3]), path.shape[0])
        on_path = np.array([np.interp(s, arc, np.asarray(path[:, i])) for i in range(3)])
        assert np.linalg.norm(np.asarray(tip) - on_path) < 2.0


def test_detector_trains_on_a_tiny_setup(arch_bank):
    tree, bank = arch_bank
    rot = projection.rotation(0.0, 0.0)
    fc, wc = TINY.fluoro, wire_shapes.WireShapeConfig()
    lumens = jax.jit(lambda b: fluoro.lumen_bank(b, rot, fc))(bank)
    state = det.make_train_state(TINY, jax.random.PRNGKey(0))

    # Three programs in all: the batch of 32 (training and, eight times, the evaluation's frames), the step, and the
    # evaluation's detection; a separate batch of 256 and a separate detect() compiled two more (~7 s on CPU).
    batch = jax.jit(lambda key: det.synthetic_batch(key, bank, lumens, rot, fc, wc, 32))
    step = jax.jit(lambda state, batch: det.train_step(state, *batch, TINY))

    for i in range(250):  # a Python loop of steps: XLA:CPU runs convolutions in a scan body far slower
        state, metrics = step(state, batch(jax.random.PRNGKey(100 + i)))
    assert np.isfinite(float(metrics["loss"]))

    images, tip_px, visible = (jnp.concatenate(a) for a in zip(*(batch(k) for k in jax.random.split(
        jax.random.PRNGKey(999), 8))))  # 256 fresh wires and noise
    (pred, conf), (pos_mm, conf2) = jax.jit(lambda p, im: (det.detect_pixels(p, im, TINY), det.detect(p, im[:4], TINY)))(
        state.params, images)
    vis = np.asarray(visible)
    err = np.linalg.norm(np.asarray(pred - tip_px), axis=-1)[vis]
    # A detector that ignores the image can do no better than the mean tip position (~5.5 px here).
    blind = np.linalg.norm(np.asarray(tip_px)[vis] - np.asarray(tip_px)[vis].mean(0), axis=-1)
    assert np.median(err) < 2.5 and np.median(err) < 0.5 * np.median(blind), (np.median(err), np.median(blind))
    # The confidence separates frames with the tip in view from frames without.
    c = np.asarray(conf)
    assert (~vis).sum() >= 5 and c[vis].mean() > c[~vis].mean() + 0.2
    # detect() reports the same position in image-plane mm.
    np.testing.assert_allclose(pos_mm, fluoro.pixel_to_uv(pred[:4], fc), atol=1e-3)
    np.testing.assert_allclose(conf2, conf[:4], atol=1e-6)


SMALL = det.DetectorConfig(channels=(4, 8), fluoro=fluoro.FluoroConfig(height_px=16, width_px=16))


def test_detect_shapes_save_load_and_errors(tmp_path):
    frames = jax.random.uniform(jax.random.PRNGKey(1), (2, 3) + SMALL.fluoro.shape)

    @jax.jit
    def init_and_detect(key, f):
        params = det.init_params(SMALL, key)
        return params, det.detect(params, f, SMALL)

    params, (pos, conf) = init_and_detect(jax.random.PRNGKey(0), frames)
    assert pos.shape == (2, 3, 2) and conf.shape == (2, 3)
    assert float(conf.min()) >= 0.0 and float(conf.max()) <= 1.0
    det.save_detector(tmp_path, params, SMALL)
    params2, cfg2 = det.load_detector(tmp_path)
    assert cfg2 == SMALL
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(params2)):
        np.testing.assert_array_equal(a, b)
    det.save_detector(tmp_path / "other", params, dataclasses.replace(SMALL, channels=(4, 4)))
    with pytest.raises(ValueError, match="retrain"):
        det.load_detector(tmp_path / "other")
    with pytest.raises(ValueError, match="divisible"):
        det.DetectorConfig(channels=(8,) * 6, fluoro=SMALL.fluoro)  # 16 px is not divisible by 2**5
    with pytest.raises(ValueError, match="configured"):
        det.detect(params, jnp.zeros((8, 8)), SMALL)
    with pytest.raises(FileNotFoundError, match="train_tip_detector"):
        det.load_detector(tmp_path / "missing")


def test_image_encoder_output_and_trunk_from_detector():
    enc = det.ImageEncoder(features=24, channels=SMALL.channels)
    frames = jax.random.uniform(jax.random.PRNGKey(1), (5,) + SMALL.fluoro.shape)

    @jax.jit
    def setup(key):
        det_params = det.init_params(SMALL, key)
        enc_params = enc.init(jax.random.fold_in(key, 1), frames)["params"]
        moved = det.encoder_params_from_detector(enc_params, det_params)
        trunk = lambda p: det.ConvTrunk(SMALL.channels).apply({"params": p}, frames)[-1]
        apply = lambda p: enc.apply({"params": p}, frames)
        grad = jax.grad(lambda p: jnp.sum(apply(p) ** 2))(moved)
        return (det_params, enc_params, moved, apply(enc_params), apply(moved), trunk(moved["trunk"]),
                trunk(det_params["trunk"]), grad)

    det_params, enc_params, moved, f_img, f_moved, trunk_moved, trunk_det, grad = setup(jax.random.PRNGKey(2))
    assert f_img.shape == (5, 24) and float(jnp.max(jnp.abs(f_img))) < 1.0
    assert jax.eval_shape(lambda f: enc.apply({"params": enc_params}, f), frames[0]).shape == (24,)
    # The encoder's trunk taken from the detector computes the detector's features.
    np.testing.assert_array_equal(trunk_moved, trunk_det)
    assert not np.allclose(f_moved, f_img)
    # Gradients reach the trunk (so the encoder can be trained with the critic loss).
    assert sum(float(jnp.sum(x * x)) for x in jax.tree_util.tree_leaves(grad["trunk"])) > 0.0
    other = jax.eval_shape(det.ImageEncoder(features=24, channels=(2, 4)).init, jax.random.PRNGKey(3), frames)
    with pytest.raises(ValueError, match="channels"):
        det.encoder_params_from_detector(other["params"], det_params)
