"""Figures a person would rather look at than read (matplotlib, Agg backend, PNG)."""
from __future__ import annotations

from pathlib import Path

__all__ = ["iterations_figure", "plot_iterations"]


def iterations_figure(metrics: dict, units: str = ""):
    """The per-iteration curves (the paper's Figure 15) as a matplotlib figure: train/test
    RMSE, Hausdorff distance between successive meshes (in mm when the capture's ``units``
    give the scale, else scene units), mean angle between geometric and shading normals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    from svflash.report.units import DEGREES, RADIANCE, length_unit, metric_label, with_unit

    iterations = metrics.get("iterations", [])
    steps = [it["iteration"] for it in iterations]
    length, factor = length_unit(units)

    def series(key, scale=1.0):
        return [it.get(key) * scale if it.get(key) is not None else float("nan") for it in iterations]

    figure, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
    axes[0].plot(steps, series("train_rmse"), "o-", label="train")
    axes[0].plot(steps, series("test_rmse"), "s-", label="test")
    best = metrics.get("best_iteration")
    if best:
        axes[0].axvline(best, color="grey", linestyle=":", label=f"kept (iteration {best})")
    axes[0].set_title("photometric RMSE")
    axes[0].set_ylabel(with_unit("RMSE", RADIANCE))
    axes[0].legend()
    axes[1].plot(steps, series("hausdorff_mean", factor), "o-", label="mean")
    axes[1].plot(steps, series("hausdorff_max", factor), "^--", label="max")
    axes[1].set_title("Hausdorff distance to the previous mesh")
    axes[1].set_ylabel(with_unit("distance", length))
    axes[1].legend()
    axes[2].plot(steps, series("normal_angle_deg"), "o-")
    axes[2].set_title("geometric vs shading normals (mean)")
    axes[2].set_ylabel(with_unit("angle", DEGREES))
    for axis in axes:
        axis.set_xlabel(metric_label("iteration"))
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
        axis.grid(alpha=0.3)
    return figure


def plot_iterations(metrics: dict, path: str | Path, units: str = "") -> Path:
    """``iterations_figure`` written (atomically) as a PNG to ``path``."""
    import matplotlib.pyplot as plt

    from svflash.io.outputs import atomic_path

    figure = iterations_figure(metrics, units)
    path = Path(path)
    try:
        with atomic_path(path) as temporary:
            figure.savefig(temporary, dpi=110)
    finally:
        plt.close(figure)
    return path
