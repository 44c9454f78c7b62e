"""The operator's mu colour scale: ordered, and never green (an overlay on grass must stay readable)."""
import numpy as np

from common.colours import mu_rgb, mu_stops


def test_scale_runs_dark_blue_to_yellow_and_is_never_green():
    mu = np.linspace(0, 1, 256)
    rgb = mu_rgb(mu).astype(int)
    assert rgb.shape == (256, 3)
    # green is never the strongest channel by a margin: no hue the eye reads as grass
    assert np.all(rgb[:, 1] <= np.maximum(rgb[:, 0], rgb[:, 2]) + 10)
    luminance = rgb @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(luminance) > -1.0)  # brighter as mu rises: readable in grey too
    assert luminance[-1] - luminance[0] > 150


def test_nan_is_mu_zero_and_shapes_are_kept():
    out = mu_rgb(np.array([[np.nan, 0.0], [1.0, 2.0]]))
    assert out.shape == (2, 2, 3) and out.dtype == np.uint8
    assert (out[0, 0] == out[0, 1]).all() and (out[1, 0] == out[1, 1]).all()
    assert mu_stops(3)[0] == "#%02x%02x%02x" % tuple(out[0, 1]) and len(mu_stops(11)) == 11
