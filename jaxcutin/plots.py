"""Crash maps of a sweep (matplotlib, PNG), apart from the numerics.

Each scenario says what its panels hold (``Scenario.map_data``): cut-in: crash %
per (ego speed, cut-in speed) pair, one panel per model and speed range; cut-out:
crash % over the lateral velocities per (velocity, front distance); car-following:
crash or not per (velocity, max deceleration).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from . import scenarios


def map_data(results: pd.DataFrame, scenario: str) -> dict[tuple, pd.DataFrame]:
    """The matrices drawn: ``{(model[, speed range]): rows x columns of crash %}``."""
    return scenarios.get(scenario).map_data(results)


def crash_maps(results: pd.DataFrame, scenario: str, path: str | Path) -> Path:
    """Draw :func:`map_data` as one PNG and write it (atomically) to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import replace_atomic

    scn = scenarios.get(scenario)
    data = scn.map_data(results)
    keys = list(data)
    ncol = scn.map_panels_per_row or len(keys)
    nrow = int(np.ceil(len(keys) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.6 * nrow), squeeze=False,
                             constrained_layout=True)
    image = None
    top = max(float(np.nanmax(m.to_numpy())) for m in data.values())
    vmax = max(10.0, 10 * np.ceil(top / 10)) if scn.map_annotate else 100.0
    for ax, key in zip(axes.flat, keys, strict=False):
        m = data[key]
        image = ax.imshow(m.to_numpy(), origin="lower", aspect="auto", cmap="Reds",
                          vmin=0, vmax=vmax, interpolation="nearest")
        ax.set_title(" ".join(str(k) for k in key), fontsize=10)
        _ticks(ax, m)
        if scn.map_annotate:
            for (i, j), v in np.ndenumerate(m.to_numpy()):
                if np.isfinite(v):
                    ax.text(j, i, f"{v:.0f}", ha="center", va="center", fontsize=7,
                            color="white" if v > 0.6 * vmax else "black")
    for ax in list(axes.flat)[len(keys):]:
        ax.set_visible(False)
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.8, label=scn.map_label)
    fig.suptitle(f"jaxcutin: {scenario} crash map", fontsize=12)
    path = Path(path)
    replace_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
    return path


def _ticks(ax, m: pd.DataFrame) -> None:
    names = {"ego_kmh": "ego speed (km/h)", "cut_in_kmh": "cut-in speed (km/h)",
             "velocity": "velocity (km/h)", "front_distance": "front distance (m)",
             "max_deceleration": "leader deceleration (g)"}
    step_x = max(1, len(m.columns) // 8)
    step_y = max(1, len(m.index) // 8)
    ax.set_xticks(range(0, len(m.columns), step_x))
    ax.set_xticklabels([f"{v:g}" for v in m.columns[::step_x]], fontsize=8)
    ax.set_yticks(range(0, len(m.index), step_y))
    whole = all(float(v).is_integer() for v in m.index)
    ax.set_yticklabels([f"{v:g}" if whole else f"{v:.2g}" for v in m.index[::step_y]],
                       fontsize=8)
    ax.set_xlabel(names.get(m.columns.name, m.columns.name), fontsize=9)  # else the column
    ax.set_ylabel(names.get(m.index.name, m.index.name), fontsize=9)
