"""``rgb_array`` frames of an env: robot, goal and cylinders, drawn with matplotlib's Agg canvas."""

from __future__ import annotations

import numpy as np

from ._core import BatchedCore


def render_rgb(core: BatchedCore, i: int = 0, size_px: int = 400) -> np.ndarray:
    """The current state of env ``i`` of ``core`` as an (H, W, 3) uint8 image.

    Draws the backbone, base, goal (red cross), contact forces and the episode's cylinders (their
    real radius) with :func:`torchcont.plotting.plot_configuration`, rasterised off-screen.

    Raises:
        ImportError: matplotlib is missing (``pip install matplotlib``).
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError('render_mode="rgb_array" needs matplotlib: pip install matplotlib') from exc
    import matplotlib.pyplot as plt

    from torchcont.plotting import plot_configuration

    sol = core.sol.index(slice(i, i + 1))
    d = float(core.distance[i])
    fig = plot_configuration(
        sol,
        core.robot,
        targets=core.goal[i : i + 1].cpu(),
        obstacles=core.obstacle_list(i),
        title=f"step {int(core.steps[i])}, distance {d:.0f} mm",
        max_ticks=4,
    )
    ax = fig.axes[0]
    ax.tick_params(labelsize=7, pad=0)  # the figure is drawn at 6.4 in and shown at size_px / 100 in
    for label in (ax.xaxis.label, ax.yaxis.label, ax.zaxis.label):
        label.set_fontsize(8)
    fig.set_size_inches(size_px / 100, size_px / 100)
    fig.set_dpi(100)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img
