"""matplotlib without a display, and PNGs written atomically: the one plotting setup of every stage.

Usage:
    plt = pyplot()
    fig, ax = plt.subplots()
    save_png(fig, "runs/x/figures/plot.png")
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (no display needed; imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig: Any, path: Path | str, dpi: int = 120, tight: bool = True) -> Path:
    """Writes ``fig`` as a PNG atomically (a reader never sees half a file) and closes it."""
    import io

    from eventvla.io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight" if tight else None)
    pyplot().close(fig)
    return atomic_write_bytes(path, buf.getvalue())
