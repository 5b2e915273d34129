"""Latent-space map (paper Fig. 2) and per-frame uncertainty plots."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from sgprob.errors import InputError
from sgprob.models.sgplvm import SGPLVM
from sgprob.plots import latent_map, plot_latent, plot_uncertainty
from sgprob.results import TrackingResult


@pytest.fixture(scope="module")
def small_sgplvm():
    t = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    Y = np.stack([np.sin(t), np.cos(t), np.sin(2 * t), 0.5 * np.cos(3 * t)], axis=1)
    return SGPLVM().fit(Y, latent_dim=2, active_set=8, rng=0, n_outer=1, maxiter=30), Y.shape[1]


class Bump3:
    """A q=3 stand-in prior whose variance grows away from the origin."""

    kind = "bump"

    def __init__(self):
        self.X = np.array([[-1.0, -0.5, 0.3], [1.0, 0.5, -0.2], [0.0, 1.0, 0.9]])

    def predict(self, x):
        x = np.asarray(x, dtype=float)
        return np.zeros(x.shape[:-1] + (7,)), 0.1 + np.sum(x**2, axis=-1)


def expected_value(prior, D, x):
    _, var = prior.predict(np.asarray(x, dtype=float)[None])
    return -0.5 * D * np.log(var[0]) - 0.5 * float(np.dot(x, x))


def test_latent_map_equals_formula_at_grid_points(small_sgplvm):
    model, D = small_sgplvm
    lm = latent_map(model, grid=25)
    assert lm.values.shape == (25, 25) and lm.D == D and lm.q == 2
    # The box contains every training latent, with a margin.
    assert lm.xs[0] < model.X[:, 0].min() and lm.xs[-1] > model.X[:, 0].max()
    assert lm.ys[0] < model.X[:, 1].min() and lm.ys[-1] > model.X[:, 1].max()
    for i, j in [(0, 0), (3, 17), (12, 12), (24, 5), (24, 24)]:
        x = np.array([lm.xs[j], lm.ys[i]])
        assert lm.values[i, j] == pytest.approx(expected_value(model, D, x), rel=1e-9, abs=1e-9)


def test_plot_latent_image_crosses_and_active_set(small_sgplvm, tmp_path):
    model, D = small_sgplvm
    out = tmp_path / "latent.png"
    ax = plot_latent(model, grid=40, out=out)
    img = ax.images[0]
    data = np.asarray(img.get_array())
    assert data.shape == (40, 40)
    x0, x1, y0, y1 = img.get_extent()
    xs, ys = np.linspace(x0, x1, 40), np.linspace(y0, y1, 40)
    # Row i of the (origin='lower') image is latent coordinate ys[i].
    for i, j in [(1, 2), (20, 30), (39, 0)]:
        assert data[i, j] == pytest.approx(expected_value(model, D, np.array([xs[j], ys[i]])), rel=1e-9)
    assert img.get_cmap().name == "gray"
    crosses = [ln for ln in ax.lines if ln.get_marker() == "x"]
    circles = [ln for ln in ax.lines if ln.get_marker() == "o"]
    assert len(crosses) == 1 and np.allclose(crosses[0].get_xydata(), model.X)
    assert len(circles) == 1 and np.allclose(circles[0].get_xydata(), model.X[model.active])
    assert ax.get_xlabel() and ax.get_ylabel()
    png = mpimg.imread(out)
    assert png.shape[0] > 100 and png.shape[1] > 100 and png[..., :3].std() > 0.05
    plt.close("all")


def test_plot_latent_q3_is_a_slice():
    prior = Bump3()
    ax = plot_latent(prior, grid=30)
    assert "slice" in ax.get_title()
    lm = latent_map(prior, grid=30)
    x = np.array([lm.xs[7], lm.ys[21], 0.0])
    assert lm.values[21, 7] == pytest.approx(-3.5 * np.log(0.1 + x @ x) - 0.5 * x @ x)
    assert not [ln for ln in ax.lines if ln.get_marker() == "o"], "no active set, no circles"
    plt.close("all")


def test_plot_latent_accepts_bundle_and_rejects_junk(small_sgplvm):
    model, _ = small_sgplvm

    class Bundle:
        prior = model

    assert plot_latent(Bundle(), grid=10).images
    with pytest.raises(InputError):
        plot_latent(object())
    with pytest.raises(InputError, match="grid"):
        latent_map(model, grid=1)
    plt.close("all")


def test_figures_are_written_at_exactly_the_path_given(small_sgplvm, tmp_path):
    """The extension names the format; none is PNG at the path as given; one matplotlib cannot write is an
    InputError naming the path (``sgprob plot-latent`` prints it on one line)."""
    model, _ = small_sgplvm
    plot_latent(model, grid=10, out=tmp_path / "latent")
    assert (tmp_path / "latent").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "latent.png").exists()
    plot_latent(model, grid=10, out=tmp_path / "latent.pdf")
    assert (tmp_path / "latent.pdf").read_bytes()[:4] == b"%PDF"
    with pytest.raises(InputError, match="latent.xyz"):
        plot_latent(model, grid=10, out=tmp_path / "latent.xyz")
    assert not (tmp_path / "latent.xyz").exists()
    plt.close("all")


def make_result(T=15, J=4, with_q=True, rng=0):
    rng = np.random.default_rng(rng)
    names = np.array(["root", "lfemur", "ltibia", "head"][:J])
    truth = np.cumsum(rng.normal(scale=0.02, size=(T, J, 3)), axis=0)
    est = truth + rng.normal(scale=0.01, size=truth.shape)
    width = np.linspace(0.01, 0.2, J)[None, :, None]
    kw = {"joints3d_q05": est - width, "joints3d_q95": est + width} if with_q else {}
    res = TrackingResult(joint_names=names, joints3d=est, root=np.zeros((T, 6)), backend="mcmc", prior="sgplvm", **kw)
    tr = TrackingResult(joint_names=names, joints3d=truth, root=np.zeros((T, 6)), backend="truth", prior="none")
    return res, tr


def test_plot_uncertainty_band_and_truth(tmp_path):
    res, tr = make_result()
    res.save(tmp_path / "r.npz")
    tr.save(tmp_path / "t.npz")
    out = tmp_path / "unc.png"
    axes = plot_uncertainty(tmp_path / "r.npz", truth=tmp_path / "t.npz", joints=["ltibia", "head"], out=out)
    assert axes.shape == (2, 3)
    ax = axes[1, 2]  # head, z
    band = ax.collections[0].get_paths()[0].vertices
    assert band[:, 1].min() == pytest.approx(res.joints3d_q05[:, 3, 2].min())
    assert band[:, 1].max() == pytest.approx(res.joints3d_q95[:, 3, 2].max())
    np.testing.assert_allclose(ax.lines[1].get_ydata(), tr.joints3d[:, 3, 2])
    assert out.stat().st_size > 5000
    plt.close("all")


def test_plot_uncertainty_defaults_and_errors():
    res, _tr = make_result()
    axes = plot_uncertainty(res)
    # Default: the joints with the widest intervals first (head, ltibia, lfemur).
    assert axes[0, 0].get_ylabel().startswith("head")
    res_noq, _ = make_result(with_q=False)
    axes = plot_uncertainty(res_noq, joints=[0])
    assert "no quantiles" in axes[0, 0].figure.texts[0].get_text()
    with pytest.raises(InputError, match="unknown joint"):
        plot_uncertainty(res, joints=["nose"])
    short, _ = make_result(T=5)
    with pytest.raises(InputError, match="frames"):
        plot_uncertainty(res, truth=short)
    plt.close("all")
