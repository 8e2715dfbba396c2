"""experiments/show_rollout.py writes a PNG (and a GIF) of a short rollout on a short wire."""

import numpy as np


def test_show_rollout_writes_png_and_gif(tmp_path, experiment_script):
    import matplotlib.image as mpimg

    # 4 segments and 3 control steps keep the three CPU compiles (reset, step, readout) short
    out = experiment_script("show_rollout").main(["--steps", "3", "--segments", "4", "--gif", "--out", str(tmp_path / "r.png")])
    img = mpimg.imread(out)
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert np.std(img[..., :3]) > 0.05  # not a blank canvas
    gif = out.with_suffix(".gif")
    assert gif.stat().st_size > 1000 and gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
