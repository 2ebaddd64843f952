"""PNG plots of closed-loop traces (matplotlib, headless Agg backend)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from robot_emu.closed_loop import Trace  # noqa: E402


def plot_trace(trace: Trace, path: str | Path, axes: Sequence[int] | None = None,
               title: str = "") -> Path:
    """One row per axis (1-based numbers in labels): q2 and q2d on the left,
    joint torque tau and motor torque tau_m on the right."""
    n_axes = trace["q2_rad"].shape[1]
    axes = list(range(n_axes)) if axes is None else list(axes)
    fig, grid = plt.subplots(len(axes), 2, figsize=(11, 1.9 * len(axes) + 0.8), sharex=True,
                             squeeze=False)
    t = trace.t_s
    for row, a in zip(grid, axes):
        left, right = row
        left.plot(t, np.degrees(trace["q2d_rad"][:, a]), "k--", lw=1.0, label="q2d")
        left.plot(t, np.degrees(trace["q2_rad"][:, a]), "C0", lw=1.2, label="q2")
        left.set_ylabel(f"axis {a + 1}\nangle (deg)")
        right.plot(t, trace["tau_m_nm"][:, a], "C3", lw=0.9, label="tau_m")
        right.plot(t, trace["tau_meas_nm"][:, a], "C2", lw=1.2, label="tau")
        right.set_ylabel("torque (N m)")
        for ax in row:
            ax.grid(True, alpha=0.3)
    grid[0][0].legend(loc="best", fontsize=8)
    grid[0][1].legend(loc="best", fontsize=8)
    grid[-1][0].set_xlabel("time (s)")
    grid[-1][1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
