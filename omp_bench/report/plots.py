"""Figure helpers: a headless matplotlib and atomic PNG + PDF writes (a killed run never leaves half a figure)."""
from __future__ import annotations

from pathlib import Path

from omp_bench.core import store

# Paper colours: blue for the reference / high-magnitude case, orange for the problem case, green for the fix.
COLORS = {"blue": "#1f77b4", "orange": "#ff7f0e", "green": "#2ca02c", "red": "#d62728", "grey": "#7f7f7f"}


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display on the bench machines)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, stem: Path, formats: tuple[str, ...] = ("png", "pdf"), dpi: int = 150) -> list[Path]:
    """Write fig as stem.png, stem.pdf, ... each atomically (core/store.replacing: a temporary file beside it, then
    renamed; a full disk is one DiskFull line); closes it."""
    stem = Path(stem)
    written = []
    try:
        for fmt in formats:
            path = stem.with_suffix(f".{fmt}")
            with store.replacing(path) as tmp:
                fig.savefig(tmp, format=fmt, dpi=dpi, bbox_inches="tight")
            written.append(path)
    finally:
        pyplot().close(fig)
    return written
