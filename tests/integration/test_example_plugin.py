"""The example third-party plugin installs into a fresh environment and runs by name.

Offline and fast: a venv without pip whose site-packages sees this environment's packages
(capframe and its dependencies) through a ``.pth`` file, and this environment's pip installs
the example into it with ``--no-deps --no-build-isolation --no-index``.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "capframe-example-plugin"


def _run(cmd, **kw):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPFRAME_")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["PIP_ROOT_USER_ACTION"] = "ignore"  # CI runs as root; this is a venv anyway
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300,
                          check=False, **kw)
    assert proc.returncode == 0, f"{cmd} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="module")
def fresh_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("example")
    env_dir = root / "env"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    query = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    site = Path(_run([str(python), "-c", query]).stdout.strip())
    # addsitedir (not a plain path line) so that this environment's own .pth files run too:
    # capframe may be an editable install, which works through one
    ours = sysconfig.get_paths()["purelib"]
    (site / "zz_parent_env.pth").write_text(f"import site; site.addsitedir({ours!r})\n")
    src = root / "capframe-example-plugin"  # build in a copy: the repository stays clean
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps",
          "--no-build-isolation", "--no-index", str(src)])
    return root, python


def test_the_fresh_env_lists_the_example_components(fresh_env):
    _, python = fresh_env
    out = _run([str(python), "-m", "capframe.cli", "plugins"]).stdout
    for name in ("handover", "grip-camera"):
        line = next(i for i, ln in enumerate(out.splitlines()) if ln.strip().startswith(name))
        provider = out.splitlines()[line + 1]
        assert "capframe-example-plugin 0.1.0" in provider, provider
    # the task passes the conformance kit there, the cue checks included
    report = _run([str(python), "-m", "capframe.cli", "check", "task", "handover"]).stdout
    assert "ok  cues: declared" in report
    # and it is not visible here: only the fresh environment has the distribution
    from capframe.plugins import build_registry

    assert "grip-camera" not in build_registry().names("evidence")


def test_an_experiment_runs_with_the_example_by_name(fresh_env):
    root, python = fresh_env
    out = root / "run"
    _run([str(python), "-m", "capframe.cli", "run", str(EXAMPLE / "handover.toml"),
          "--out", str(out), "--workers", "1", "--no-plots",
          "--set", "experiment.record_contributions=true"], cwd=root)
    manifest = json.loads((out / "manifest.json").read_text())
    assert "capframe-example-plugin 0.1.0" in manifest["components"]["task"]
    assert "capframe-example-plugin 0.1.0" in manifest["components"]["evidence"][1]
    with open(out / "returns.csv", newline="") as f:
        rows = list(csv.reader(f))[1:]
    assert len(rows) == 2 * 3 * 2 * 40  # agents x trials x persons x episodes
    with open(out / "contributions.csv", newline="") as f:
        contrib = list(csv.reader(f))[1:]
    assert {r[4] for r in contrib} == {"policy", "grip-camera"}
    # the camera moves grip towards the truth: down for the person who cannot grip
    camera = [(r[2], float(r[6]) - float(r[7])) for r in contrib if r[4] == "grip-camera"]
    assert np.mean([d for c, d in camera if c == "none"]) > 0     # before - alone > 0
    assert np.mean([d for c, d in camera if c == "grip"]) < 0
    summary = json.loads((out / "summary.json").read_text())
    est = summary["agents"]["rlc"]["estimates"]["final_correct_by_capability"]
    assert est == {"grip=0": 1.0, "grip=1": 1.0}


def test_the_guide_alone_makes_an_installable_plugin(fresh_env):
    """A newcomer's path: the files the guide names (its code blocks headed by a file name,
    and the empty ``__init__.py`` of its layout), installed, listed and run by name."""
    import re

    root, python = fresh_env
    guide = (REPO / "docs" / "plugins.md").read_text()
    pkg = root / "my-plugin"
    (pkg / "src" / "my_tasks").mkdir(parents=True)
    (pkg / "src" / "my_tasks" / "__init__.py").write_text("")
    written = []
    for body in re.findall(r"```[a-z]+\n(.*?)```", guide, re.DOTALL):
        head = body.splitlines()[0]
        if head.startswith("# my_tasks/"):
            path = pkg / "src" / head[2:].strip()
        elif head.startswith("# my-plugin/"):
            path = pkg / head[len("# my-plugin/"):].strip()
        else:
            continue
        path.write_text(body)
        written.append(path.name)
    assert sorted(written) == ["doorbell.py", "head_turn.py", "pyproject.toml"]
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps",
          "--no-build-isolation", "--no-index", str(pkg)])
    listing = _run([str(python), "-m", "capframe.cli", "plugins"]).stdout
    assert listing.count("from my-plugin 0.1.0") == 2  # doorbell and head-turn
    config = root / "my.toml"
    config.write_text('seed = 2\n[experiment]\ntrials = 2\nepisodes = 20\nagents = ["rlc"]\n'
                      'init = "all-capable"\n[task]\nname = "doorbell"\nmax_steps = 30\n'
                      '[pretrain]\nepisodes = 200\n[[evidence]]\nname = "policy"\n'
                      '[[evidence]]\nname = "head-turn"\nreliability = 0.8\n')
    out = root / "my-run"
    _run([str(python), "-m", "capframe.cli", "run", str(config), "--out", str(out),
          "--workers", "1", "--no-plots"], cwd=root)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["agents"]["rlc"]["runs"] == 2 * 2  # trials x persons
