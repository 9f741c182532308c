"""Saving a matplotlib figure as a PNG (the evaluation plots; the camera-stream panels are drawn with OpenCV)."""
from __future__ import annotations

from pathlib import Path


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Lay out ``fig`` tightly, write it to ``path`` (parent folders created), close it; returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=dpi)
    plt.close(fig)
    return p
