"""Smoke tests for jgranular.plot: each helper runs headless on a tiny scene."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import jgranular as jg  # noqa: E402
import jgranular.plot as jplot  # noqa: E402


@pytest.fixture(scope="module")
def run():
    scene = jg.two_blocks(40)
    force = jg.SwitchingForce(0.5, 1.0)
    traj = jg.simulate(scene, force, 3.0, 0.1, save_at=np.linspace(0.5, 3.0, 6))
    return scene, force, traj


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def test_eulerian_panels(run):
    scene, force, traj = run
    fig = jplot.eulerian_panels(traj, scene, exact=jg.exact.two_blocks(scene, force, traj.t))
    assert isinstance(fig, Figure)


def test_trajectory_fan(run):
    scene, force, traj = run
    ex = jg.exact.two_blocks(scene, force, traj.t)
    fig = jplot.trajectory_fan(traj, every=7, labels=np.where(scene.X0 < 0, "left", "right"),
                               exact=ex, title="fan")
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    # every 7th of 40 plus the 4 block edges, simulated and exact
    assert len(ax.lines) >= 2 * 6
    assert isinstance(jplot.trajectory_fan(traj), Figure)
    with pytest.raises(ValueError, match="labels"):
        jplot.trajectory_fan(traj, labels=np.zeros(3))


def test_density_on_grid(run):
    scene, _, traj = run
    x = np.linspace(-1.2, 1.2, 50)
    img = jplot.density_on_grid(traj, scene, x)
    assert img.shape == (traj.t.shape[0], 50)
    # float64 run: ρ ≤ ρ* = 1 and ρ = 1 inside a block up to round-off (measured 3.6e-15)
    assert np.all(img >= 0) and np.max(img) <= 1 + 1e-13
    # t = 0: inside a block ρ = 1, far outside 0
    assert img[0, np.argmin(np.abs(x + 0.6))] == pytest.approx(1.0, rel=1e-13)
    assert img[0, 0] == 0.0
    rel = jplot.density_on_grid(traj, scene, x, relative=True)
    np.testing.assert_array_equal(rel, img)  # ρ* = 1: divided by exactly 1


def test_density_image(run):
    scene, _, traj = run
    fig = jplot.density_image(traj, scene, nx=30, relative=True, title="ρ/ρ*")
    assert isinstance(fig, Figure)


def test_animate_writes_gif(run, tmp_path):
    scene, force, traj = run
    path = jplot.animate(traj, scene, tmp_path / "sub" / "blocks.gif",
                         exact=jg.exact.two_blocks(scene, force, traj.t), every=2, dpi=30)
    assert path.exists() and path.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    with pytest.raises(ValueError, match="gif"):
        jplot.animate(traj, scene, tmp_path / "blocks.mp4")
