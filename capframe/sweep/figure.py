"""``sweep.png``: each metric family (early return, every capability right at the end, pairs
until right) against each swept key, one line per agent, the mean over seeds and the other
keys' values with its stratified-bootstrap 95 % interval."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from capframe.sweep.table import bootstrap

FAMILIES = (("early_return", "early return"), ("right.all", "all capabilities right at end"),
            ("pairs_until_right", "pairs until right\n(median, runs right at end)"))


def _label(value: str) -> str:
    return value if len(value) <= 14 else value[:13] + "…"


def _series(header, body, key: str, metric: str):
    """x labels, and per x value (mean, low, high) over the rows with that value,
    stratified by the other swept keys."""
    kcol, mcol = header.index(key), header.index(metric)
    status = header.index("status")
    others = [i for i, h in enumerate(header[2:status], start=2) if i != kcol]
    xs = list(dict.fromkeys(r[kcol] for r in body))
    stats = []
    for x in xs:
        strata: dict[tuple, list[float]] = {}
        for r in body:
            if r[kcol] == x and r[status] == "ok" and r[mcol] != "":
                strata.setdefault(tuple(r[i] for i in others), []).append(float(r[mcol]))
        stats.append(bootstrap([np.array(v) for v in strata.values()]))
    return [str(x) for x in xs], np.array(stats, float).reshape(-1, 3)


def plot_sweep(out: Path, header, body, keys) -> Path | None:
    """Draw ``DIR/sweep.png``; None when nothing finished or nothing was swept."""
    from capframe.plotting import _plt

    metrics = header[header.index("error") + 1:]
    agents = list(dict.fromkeys(m.split(".", 1)[0] for m in metrics))
    families = [(f, t) for f, t in FAMILIES if any(m.endswith("." + f) for m in metrics)]
    if not keys or not families:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(families), len(keys), squeeze=False,
                             figsize=(4.2 * len(keys), 3.2 * len(families)))
    try:
        return _draw(fig, axes, header, body, keys, families, agents, metrics, Path(out))
    finally:
        plt.close(fig)


def _draw(fig, axes, header, body, keys, families, agents, metrics, out: Path) -> Path:
    from capframe.plotting import COLORS

    for col, key in enumerate(keys):
        for row, (family, title) in enumerate(families):
            ax = axes[row][col]
            for agent in agents:
                metric = f"{agent}.{family}"
                if metric not in metrics:
                    continue
                labels, st = _series(header, body, key, metric)
                try:
                    x = np.array([float(json.loads(v)) for v in labels])
                except (ValueError, TypeError):
                    x = np.arange(len(labels))
                    ax.set_xticks(x, [_label(v) for v in labels], rotation=20)
                err = np.abs(np.nan_to_num(st[:, 1:] - st[:, :1], nan=0.0)).T
                ax.errorbar(x, st[:, 0], yerr=err, marker="o", capsize=3, lw=1,
                            color=COLORS.get(agent), label=agent)
            ax.set_xlabel(key)
            ax.set_ylabel(title)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("mean over seeds and other keys\n95 % stratified bootstrap interval",
                 fontsize=9)
    fig.tight_layout()
    path = out / "sweep.png"
    fig.savefig(path, dpi=90)
    return path
