"""Figures a person would rather look at than read (matplotlib, Agg backend, PNG)."""
from __future__ import annotations

from pathlib import Path

__all__ = ["plot_iterations"]


def plot_iterations(metrics: dict, path: str | Path) -> Path:
    """The per-iteration curves (the paper's Figure 15): train/test RMSE, Hausdorff distance
    between successive meshes, mean angle between geometric and shading normals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    iterations = metrics.get("iterations", [])
    steps = [it["iteration"] for it in iterations]

    def series(key):
        return [it.get(key) if it.get(key) is not None else float("nan") for it in iterations]

    figure, axes = plt.subplots(1, 3, figsize=(12, 3.4), constrained_layout=True)
    axes[0].plot(steps, series("train_rmse"), "o-", label="train")
    axes[0].plot(steps, series("test_rmse"), "s-", label="test")
    best = metrics.get("best_iteration")
    if best:
        axes[0].axvline(best, color="grey", linestyle=":", label=f"kept (iteration {best})")
    axes[0].set_title("photometric RMSE")
    axes[0].legend()
    axes[1].plot(steps, series("hausdorff_mean"), "o-", label="mean")
    axes[1].plot(steps, series("hausdorff_max"), "^--", label="max")
    axes[1].set_title("Hausdorff distance to the previous mesh")
    axes[1].legend()
    axes[2].plot(steps, series("normal_angle_deg"), "o-")
    axes[2].set_title("geometric vs shading normals (mean, °)")
    from matplotlib.ticker import MaxNLocator

    for axis in axes:
        axis.set_xlabel("iteration")
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
        axis.grid(alpha=0.3)
    path = Path(path)
    from svflash.io.outputs import atomic_path
    try:
        with atomic_path(path) as temporary:
            figure.savefig(temporary, dpi=110)
    finally:
        plt.close(figure)
    return path
