"""Figure writing shared by every package (evaluation, analysis, the study report, the simulator's
snapshots): matplotlib on the headless Agg backend and atomic PNG writes. A leaf: it imports only
:mod:`aqf.io`, so a package that draws does not import another one's internals."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aqf.io import atomic_path


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (every figure writer of the project uses it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path) -> Path:
    """Writes a matplotlib figure as PNG atomically (creating the folder) and closes it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def save_png(array: np.ndarray, path: str | Path) -> Path:
    """Writes an (H, W, 3) uint8 RGB array as PNG atomically, creating the folder."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Image.fromarray(array).save(tmp, format="PNG")
    return path


__all__ = ["pyplot", "save_figure", "save_png"]
