"""experiments/show_vessel.py writes a PNG of an arch."""

import numpy as np


def test_show_vessel_writes_png(tmp_path, experiment_script):
    import matplotlib.image as mpimg

    out = experiment_script("show_vessel").main(["--type", "II", "--seed", "1", "--lao-deg", "20", "--out", str(tmp_path / "a.png")])
    img = mpimg.imread(out)
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert np.std(img[..., :3]) > 0.05  # not a blank canvas
