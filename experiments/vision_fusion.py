"""Policy evidence, vision evidence and both, side by side on the navigation task.

One config (``configs/vision.toml``, or ``configs/vision-quick.toml``) holds both
``[[evidence]]`` tables; each variant switches them with the fusion controls (``enabled``)
and sets the detector, so every variant shares the config's seed, the persons, and one
policy bank (pre-trained by the first variant, loaded by the others):

* ``policy``: policy evidence alone (the paper).
* ``vision-good`` / ``vision-poor``: the simulated detector alone, good (score means 1 and 0,
  sd 0.5: d' = 2) or near chance (sd 5: d' = 0.2).
* ``both-good`` / ``both-poor``: policy evidence and that detector fused.
* ``both-good-tempered``: the same with the policy evidence's weight at 0.25 (a fusion
  control: trust the policy's evidence less).
* ``capframe``, ``capframe+vision-good``, ``capframe+vision-poor``: capframe's recommended
  estimator (outcome evidence, learned-choice policy evidence, probing, the change model)
  alone and with each detector added.

Measured, per variant, over every trial and person: the fraction of runs whose thresholded
estimate (each capability present iff its marginal >= d) is right, at every evidence step
(the estimate a robot holds, carried forward from its last update), its mean over the first
``horizon`` pairs ("accuracy area", higher is right sooner), the final fractions from the
experiment summary, and from ``contributions.csv`` how far each source alone moved each
capability towards the truth.

Run: ``python experiments/vision_fusion.py configs/vision.toml --out runs/vision --workers 2``
(writes ``vision.json`` and the figures ``vision-accuracy.png``, ``vision-contributions.png``
into ``--out``; ``--figures docs/figures`` copies them there).
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import shutil
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from capframe.config import config_from_mapping
from capframe.experiment import run_experiment
from capframe.results import read_estimates

GOOD = {"mean_present": 1.0, "mean_absent": 0.0, "sd_present": 0.5, "sd_absent": 0.5}
"""A good detector: d' = (1 - 0) / 0.5 = 2 per frame."""
POOR = {"mean_present": 1.0, "mean_absent": 0.0, "sd_present": 5.0, "sd_absent": 5.0}
"""A near-chance detector: d' = 0.2 per frame."""
MARGIN = 0.05
"""The stated margin: fused with a near-chance detector, the accuracy area (fraction of runs
right, averaged over the evidence steps) may fall at most this much below policy alone."""
TEMPERED = 0.25
"""The policy evidence's weight in ``both-good-tempered``."""
VARIANTS: dict[str, tuple[float, dict | None]] = {
    "policy": (1.0, None),
    "vision-good": (0.0, GOOD),
    "vision-poor": (0.0, POOR),
    "both-good": (1.0, GOOD),
    "both-poor": (1.0, POOR),
    "both-good-tempered": (TEMPERED, GOOD),
    "capframe": (1.0, None),
    "capframe+vision-good": (1.0, GOOD),
    "capframe+vision-poor": (1.0, POOR),
}
"""name -> (weight of the policy evidence, 0 for off; the vision source's detector, None
for off). The ``capframe`` variants replace the paper's policy evidence with capframe's
recommended estimator (the default ``[[evidence]]`` tables, probing, the change model),
the vision source added to it where a detector is named."""
PAPER_VARIANTS = tuple(n for n in VARIANTS if not n.startswith("capframe"))


def variant_config(raw: dict[str, Any], name: str) -> dict[str, Any]:
    """The base config with the evidence tables switched for variant ``name``."""
    policy_weight, detector = VARIANTS[name]
    data = copy.deepcopy(raw)
    if name.startswith("capframe"):
        from capframe.config import recommended_evidence

        vision = next(t for t in data.get("evidence", []) if t.get("name") == "vision")
        data["evidence"] = recommended_evidence()
        if detector is not None:
            data["evidence"].append({**vision, **detector, "enabled": True})
        data.get("agent", {}).pop("probe", None)  # the paper's settings: back to defaults
        data.get("capability_model", {}).pop("change_rate", None)
        data.setdefault("experiment", {})["record_contributions"] = True
        return data
    tables = data.get("evidence", [])
    kinds = {t.get("name"): t for t in tables}
    if set(kinds) != {"policy", "vision"}:
        raise ValueError("the vision experiment's config needs exactly one [[evidence]] table "
                         f"named 'policy' and one named 'vision', got {sorted(kinds)}")
    kinds["policy"]["enabled"] = policy_weight > 0
    if policy_weight > 0:
        kinds["policy"]["weight"] = policy_weight
    kinds["vision"]["enabled"] = detector is not None
    if detector is not None:
        kinds["vision"].update(detector)
    data.setdefault("experiment", {})["record_contributions"] = True
    return data


def accuracy_curve(estimates, space, threshold: float, horizon: int, every: int
                   ) -> np.ndarray:
    """Fraction of runs right (every capability on the right side of d) at steps
    ``0, every, ..., horizon``, each run's estimate carried forward from its last update."""
    grid = np.arange(0, horizon + 1, every)
    rows = []
    for (_, combo), seq in sorted(estimates.items()):
        true = space.combination_index(combo)
        present = np.array([bool(true >> j & 1) for j in range(space.k)])
        steps = np.array([s for s, _ in seq])
        right = ((np.array([m for _, m in seq]) >= threshold) == present).all(axis=1)
        at = np.searchsorted(steps, grid, side="right") - 1  # last update at or before t
        rows.append(right[at])
    return grid, np.array(rows, dtype=float).mean(axis=0)


def _logit(p: float) -> float:
    p = min(max(p, 1e-12), 1.0 - 1e-12)
    return float(np.log(p / (1.0 - p)))


def source_shifts(path: Path, space, first: int = 10) -> dict[str, dict[str, float]]:
    """Mean log-odds shift of each capability's marginal by each source alone, over each
    run's first ``first`` recorded updates (where the estimate is decided), signed towards
    the truth (positive: the source moved the capability the right way), per source and
    ``capability=truth`` (``fast=1``: persons with ``fast``)."""
    sums: dict = defaultdict(float)
    counts: dict = defaultdict(int)
    seen: dict = defaultdict(set)
    with open(path, newline="") as f:
        for row in list(csv.reader(f))[1:]:
            agent, trial, combo, step, source, cap, before, alone, _after = row
            steps = seen[(agent, trial, combo)]
            if step not in steps:
                if len(steps) >= first:
                    continue
                steps.add(step)
            present = space.has(space.combination_index(combo), cap)
            shift = _logit(float(alone)) - _logit(float(before))
            key = (source, f"{cap}={int(present)}")
            sums[key] += shift if present else -shift
            counts[key] += 1
    out: dict[str, dict[str, float]] = {}
    for (source, cap), total in sorted(sums.items()):
        out.setdefault(source, {})[cap] = total / counts[(source, cap)]
    return out


def run_variants(config: str | Path | dict, out: str | Path, *, workers: int = 2,
                 variants=tuple(VARIANTS), horizon: int | None = None, every: int = 10,
                 plots: bool = True, run: bool = True, log=print) -> dict[str, Any]:
    """Run every variant of ``config`` (a TOML path or its parsed dict) into ``out/NAME``;
    return (and write ``out/vision.json``) the table. ``run=False`` only re-reads the
    variants' finished runs in ``out`` (new tables and figures without new runs)."""
    out = Path(out)
    if isinstance(config, dict):
        raw, config = config, "<dict>"
    else:
        config = Path(config)
        raw = tomllib.loads(config.read_text())
    out.mkdir(parents=True, exist_ok=True)
    bank = None
    results: dict[str, Any] = {"config": str(config), "variants": {}}
    curves = {}
    for name in variants:
        cfg = config_from_mapping(variant_config(raw, name), source=f"{config} [{name}]")
        space = cfg.task.spec.factory(cfg.task.params).capability_space
        if run:
            summary = run_experiment(cfg, out / name, workers=workers, bank_path=bank,
                                     plots=False, log=lambda m: None)
        else:
            summary = json.loads((out / name / "summary.json").read_text())
        wall = summary["wall_time_s"]["total"]
        bank = bank or out / name / "bank.npz"
        estimates = read_estimates(out / name, space.names)["rlc"]
        h = horizon or min(seq[-1][0] for seq in estimates.values())
        grid, acc = accuracy_curve(estimates, space, cfg.agent.threshold, h, every)
        curves[name] = (grid, acc)
        est = summary["agents"]["rlc"]["estimates"]
        results["variants"][name] = {
            "accuracy_area": float(acc.mean()), "horizon": int(h),
            "right_at_horizon": float(acc[-1]),
            "runs_all_right_at_end": est["runs_all_right_at_end"],
            "final_correct_by_capability": est["final_correct_by_capability"],
            "median_steps_until_right_for_good": est["median_steps_until_right_for_good"],
            "early_return": summary["agents"]["rlc"]["early_mean"],
            "shift_towards_truth": source_shifts(out / name / "contributions.csv", space),
            "wall_time_s": round(wall, 1), "online_s": summary["wall_time_s"]["online"],
        }
        log(f"{name:<12} accuracy area {acc.mean():.3f}  right at end "
            f"{est['runs_all_right_at_end']:.2f}  ({wall:.1f} s)")
    # the same horizon for every variant: the shortest
    h = min(v["horizon"] for v in results["variants"].values())
    for name, (grid, acc) in curves.items():
        keep = grid <= h
        curves[name] = (grid[keep], acc[keep])
        results["variants"][name]["accuracy_area"] = float(acc[keep].mean())
        results["variants"][name]["horizon"] = int(h)
        results["variants"][name]["right_at_horizon"] = float(acc[keep][-1])
    (out / "vision.json").write_text(json.dumps(results, indent=2))
    if plots:
        results["figures"] = [str(p) for p in plot(curves, results, out)]
    return results


def plot(curves, results, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = {"policy": ("k", "-"), "vision-good": ("tab:blue", "--"),
             "vision-poor": ("tab:orange", "--"), "both-good": ("tab:blue", "-"),
             "both-poor": ("tab:orange", "-"), "both-good-tempered": ("tab:green", "-"),
             "capframe": ("tab:red", "-"), "capframe+vision-good": ("tab:purple", "-"),
             "capframe+vision-poor": ("tab:brown", "-")}
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, (grid, acc) in curves.items():
        color, ls = style.get(name, (None, "-"))
        ax.plot(grid[1:], acc[1:], ls, color=color, label=name)
    ax.set_xscale("log")
    ax.set_xlabel("evidence pairs (non-exploratory steps, log scale)")
    ax.set_ylabel("fraction of runs with every capability right")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("navigation, rlc: policy evidence, vision, both")
    fig.tight_layout()
    paths = [out / "vision-accuracy.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    fused = [n for n in curves if n.startswith("both") or n.startswith("capframe+")]
    if fused:
        fig, axes = plt.subplots(1, len(fused), figsize=(4 * len(fused), 3.5), sharey=True)
        for ax, name in zip(np.atleast_1d(axes), fused):
            shifts = results["variants"][name]["shift_towards_truth"]
            caps = sorted({c for per in shifts.values() for c in per})
            width = 0.8 / max(1, len(shifts))
            for i, (source, per) in enumerate(sorted(shifts.items())):
                ax.bar(np.arange(len(caps)) + i * width, [per.get(c, 0.0) for c in caps],
                       width, label=source)
            ax.set_xticks(np.arange(len(caps)) + width * (len(shifts) - 1) / 2, caps)
            ax.axhline(0, color="k", lw=0.5)
            ax.set_title(name)
        np.atleast_1d(axes)[0].set_ylabel("mean log-odds shift towards\nthe truth, first 10 updates")
        np.atleast_1d(axes)[0].legend()
        fig.tight_layout()
        paths.append(out / "vision-contributions.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--out", required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--figures", default=None, help="Copy the figures into this folder.")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS),
                    help=f"which variants (default all): {', '.join(VARIANTS)}")
    args = ap.parse_args()
    res = run_variants(args.config, args.out, workers=args.workers,
                       variants=tuple(args.variants))
    print(json.dumps({n: {k: v[k] for k in ("accuracy_area", "right_at_horizon",
                                           "runs_all_right_at_end", "wall_time_s")}
                      for n, v in res["variants"].items()}, indent=2))
    if args.figures:
        for p in res.get("figures", []):
            shutil.copy(p, Path(args.figures) / Path(p).name)


if __name__ == "__main__":
    main()
