"""The factored capability model's update against the exact joint's, side by side.

One update is what a batch of ``l = 10`` steps of outcome evidence gives on a task whose
actions each need one capability (errands): up to 10 factors of one capability each, merged
per scope (here 6 distinct scopes), with the default change rate. ``--pairs`` adds a
factor over two capabilities per batch (an action needing two), which merges blocks. The
joint gets the same factors expanded to ``2**k`` numbers (up to k = 16). Each timing is
the median of ``--repeats`` runs of ``--updates`` updates, marginals read after each (what
the session does), in this process.

``--accuracy``: the approximation instead of the time. At k = 12 with a pair factor in
every batch (the pairs chain the capabilities together, so blocks must merge), the largest
gap between the factored model's marginals and the exact joint's over every update, and
the share of updates where the two disagree on a capability's side of d = 0.5, for several
``max_block``.

Run: ``python benchmarks/bench_factored.py`` (about 20 s) and ``--accuracy``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from capframe.capabilities import CapabilitySpace
from capframe.factors import expand
from capframe_plugins.models.factored import FactoredCapabilityModel
from capframe_plugins.models.joint import JointCapabilityModel


def batches(k: int, n: int, pairs: bool, seed: int = 0) -> list[list]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        caps = sorted(set(rng.integers(0, k, size=6).tolist()))
        batch = [((j,), rng.normal(scale=1.0, size=2)) for j in caps]
        if pairs and k > 1:
            a, b = sorted(rng.choice(k, size=2, replace=False).tolist())
            batch.append(((a, b), rng.normal(scale=0.3, size=4)))
        out.append(batch)
    return out


def time_updates(model, data, dense: bool, k: int) -> float:
    feed = [expand(b, k) for b in data] if dense else data
    t0 = time.perf_counter()
    for item in feed:
        if dense:
            model.update(item)
        else:
            model.update_factors(item)
        model.marginals
    return (time.perf_counter() - t0) / len(feed) * 1e6


def accuracy(k: int = 12, updates: int = 300) -> None:
    space = CapabilitySpace(tuple(f"c{j}" for j in range(k)))
    data = batches(k, updates, True, seed=1)
    print("| max_block | projected updates | largest marginal gap | updates deciding a "
          "capability differently |")
    print("|---|---|---|---|")
    for max_block in (12, 6, 3, 1):
        joint = JointCapabilityModel(space, space.independent_log_prior(0.8),
                                     change_rate=1e-4)
        fact = FactoredCapabilityModel(space, 0.8, change_rate=1e-4, max_block=max_block)
        gap, differ = 0.0, 0
        for batch in data:
            joint.update(expand(batch, k))
            fact.update_factors(batch)
            mj, mf = joint.marginals, fact.marginals
            gap = max(gap, float(np.abs(mj - mf).max()))
            differ += bool(((mj >= 0.5) != (mf >= 0.5)).any())
        print(f"| {max_block} | {fact.projections} | {gap:.2e} | {differ} of {updates} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ks", type=int, nargs="+", default=[4, 8, 12, 16, 24])
    ap.add_argument("--updates", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pairs", action="store_true")
    ap.add_argument("--accuracy", action="store_true")
    args = ap.parse_args(argv)
    if args.accuracy:
        accuracy()
        return
    print("| k | factored µs/update | exact joint µs/update | joint / factored | blocks |")
    print("|---|---|---|---|---|")
    for k in args.ks:
        space = CapabilitySpace(tuple(f"c{j}" for j in range(k)))
        data = batches(k, args.updates, args.pairs)
        fact, joint = [], []
        for _ in range(args.repeats):
            model = FactoredCapabilityModel(space, 0.8, change_rate=1e-4)
            fact.append(time_updates(model, data, False, k))
            if k <= 16:
                j = JointCapabilityModel(space, space.independent_log_prior(0.8),
                                         change_rate=1e-4)
                joint.append(time_updates(j, data, True, k))
        f = statistics.median(fact)
        jt = statistics.median(joint) if joint else None
        print(f"| {k} | {f:.1f} | {'-' if jt is None else f'{jt:.1f}'} | "
              f"{'-' if jt is None else f'{jt / f:.1f}x'} | {len(model.blocks)} |")


if __name__ == "__main__":
    main()
