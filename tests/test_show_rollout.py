"""experiments/show_rollout.py writes a PNG (and a GIF) of a short rollout on a short wire."""

import importlib.util
from pathlib import Path

import numpy as np


def _load(name):
    path = Path(__file__).parents[1] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_show_rollout_writes_png_and_gif(tmp_path):
    import matplotlib.image as mpimg

    # 4 segments and 3 control steps keep the three CPU compiles (reset, step, readout) short
    out = _load("show_rollout").main(["--steps", "3", "--segments", "4", "--gif", "--out", str(tmp_path / "r.png")])
    img = mpimg.imread(out)
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert np.std(img[..., :3]) > 0.05  # not a blank canvas
    gif = out.with_suffix(".gif")
    assert gif.stat().st_size > 1000 and gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
