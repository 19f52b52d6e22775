"""Tasks written outside the project, with no transition model: the paper's estimator
against capframe's (docs/estimator.md, "Tasks written outside the project").

* ``doorbell``: the plugin guide's task (the first ``python`` block of docs/plugins.md, run
  in-process), its section 3 config with ``init = "random"``.
* ``handover``: the example distribution's task (examples/capframe-example-plugin), 30
  trials x 100 episodes, pre-training 1000 episodes per person.

Both estimators on the same seed: capframe's (no ``[[evidence]]``: outcome evidence from
the pre-training counts, since neither task declares a model) and the paper's (policy
evidence alone, ``probe = 0``, ``change_rate = 0``).

Run: ``python experiments/outside_tasks.py --out runs/outside [--workers 2]``.
"""

from __future__ import annotations

import argparse
import copy
import re
import sys
import tomllib
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = {"evidence": [{"name": "policy"}], "agent": {"probe": 0.0},
         "capability_model": {"change_rate": 0.0}}


def paper(raw: dict) -> dict:
    out = copy.deepcopy(raw)
    out["evidence"] = PAPER["evidence"]
    out.setdefault("agent", {}).update(PAPER["agent"])
    out.setdefault("capability_model", {}).update(PAPER["capability_model"])
    return out


def doorbell():
    guide = (ROOT / "docs" / "plugins.md").read_text()
    code = re.findall(r"```python\n(.*?)```", guide, re.DOTALL)[0]
    mod = types.ModuleType("guide_doorbell")
    sys.modules["guide_doorbell"] = mod  # so that worker processes can unpickle it
    exec(compile(code, "docs/plugins.md", "exec"), mod.__dict__)
    block = next(b for b in re.findall(r"```toml\n(.*?)```", guide, re.DOTALL)
                 if b.splitlines()[0].strip() == "# doorbell.toml")
    raw = tomllib.loads(block)
    raw["experiment"]["init"] = "random"
    return [mod], raw


def handover():
    sys.path.insert(0, str(ROOT / "examples" / "capframe-example-plugin" / "src"))
    import capframe_example.camera as camera
    import capframe_example.handover as task

    raw = {"seed": 0, "task": {"name": "handover"}, "pretrain": {"episodes": 1000},
           "experiment": {"trials": 30, "episodes": 100, "early_episodes": 20}}
    return [task, camera], raw


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    from capframe import plugins
    from capframe.cli import format_summary
    from capframe.config import config_from_mapping
    from capframe.experiment import run_experiment

    for name, build in (("doorbell", doorbell), ("handover", handover)):
        modules, raw = build()
        reg = plugins.build_registry(extra_plugins=modules)
        plugins._cached = reg  # workers and the run see the in-process plugins
        for estimator, data in (("capframe", raw), ("paper", paper(raw))):
            cfg = config_from_mapping(data, registry=reg, source=f"{name} {estimator}")
            summary = run_experiment(cfg, args.out / f"{name}-{estimator}",
                                     workers=args.workers, plots=False, log=lambda m: None)
            print(f"{name}, {estimator}'s estimator:\n{format_summary(summary)}\n", flush=True)


if __name__ == "__main__":
    main()
