"""Figure helpers: a headless matplotlib and atomic PNG + PDF writes (a killed run never leaves half a figure)."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

# Paper colours: blue for the reference / high-magnitude case, orange for the problem case, green for the fix.
COLORS = {"blue": "#1f77b4", "orange": "#ff7f0e", "green": "#2ca02c", "red": "#d62728", "grey": "#7f7f7f"}


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display on the bench machines)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_figure(fig, stem: Path, formats: tuple[str, ...] = ("png", "pdf"), dpi: int = 150) -> list[Path]:
    """Write fig as stem.png, stem.pdf, ... each atomically (temp file in the same folder, then rename); closes it."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    written = []
    try:
        for fmt in formats:
            path = stem.with_suffix(f".{fmt}")
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            os.close(fd)
            try:
                fig.savefig(tmp, format=fmt, dpi=dpi, bbox_inches="tight")
                os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a figure is for everyone to read
                os.replace(tmp, path)
            except BaseException:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
                raise
            written.append(path)
    finally:
        pyplot().close(fig)
    return written
