"""What every ``companion analyze`` report shares: the Report record, figures, number format.

Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas (no pyplot
state, no display).
"""

import dataclasses
import math
import os

from companion.errors import OutputFileError

GAP_FACTOR = 2.0  # an interval longer than this many median intervals is a gap


@dataclasses.dataclass(frozen=True, slots=True)
class Report:
    """What :func:`analyze` wrote: report.md's path, the figures' paths, the log's Truncation
    (or None) and a few summary lines for the terminal; verdict: ``pass``, ``attention`` or
    ``fail``; failed: why the analysis could not do its main job (an IMU too slow to integrate),
    or None."""

    path: str
    figures: tuple
    truncated: object
    lines: tuple
    verdict: str = "pass"
    failed: str | None = None


def save(fig, out_dir, name):
    path = os.path.join(out_dir, name)
    try:
        fig.savefig(path, dpi=90)
    except OSError as exc:
        raise OutputFileError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return path


def figure(rows, title, *, fast=False):
    """A figure of rows axes sharing x. fast: fixed margins instead of the constrained layout
    (which takes most of a session figure's drawing time)."""
    from matplotlib.figure import Figure

    height = 2.6 * rows
    fig = Figure(figsize=(9.0, height), layout=None if fast else "constrained")
    if fast:
        fig.subplots_adjust(left=0.1, right=0.98, top=1.0 - 0.45 / height, bottom=0.55 / height,
                            hspace=0.3)
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    fig.suptitle(title, fontsize=10)
    return fig, axes


def fmt(x, digits=2):
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"
