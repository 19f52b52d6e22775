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
