"""Every shell command in README.md and docs/ is executed here or accounted for.

A command is a line (joined over trailing backslashes) of a ``sh``/``bash``/``console``/
``shell`` code block. Each one is either

* **executed** here, in a fresh folder per page (so ``runs/...`` and ``--bank`` paths work as
  written), at reduced size: every ``configs/X.toml`` it names is replaced by a copy with one
  trial, a few episodes and a short pre-training; ``capframe run``/``pretrain`` also get
  ``--no-plots`` and the same sizes as ``--set`` (last, so that they win over the page's own
  ``--set experiment.trials=20``); ``--trials N`` becomes 1 and ``--seeds`` keeps the first seed;
  the bank check at the end of pre-training plays 2 greedy episodes instead of 100;
* or listed in ``ELSEWHERE`` with the test that runs it (which must exist), and why not here.

Commands with a DQN learner take minutes even at that size; they run, page by page in the
same way, under ``pytest -m slow`` (``test_the_dqn_commands_of_each_page_run``).

A command in no list fails the test: add it to ``ELSEWHERE`` with its test, or make sure it
runs here. Relative links in README.md and docs/**/*.md must point to existing files, and no
page may point at ``DESIGN.md`` or ``../shared``.
"""

from __future__ import annotations

import glob
import importlib.util
import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from click.testing import CliRunner

from capframe.cli import main as capframe_cli

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SHELL = {"sh", "bash", "console", "shell"}
COMMAND_WORDS = ("capframe", "python", "python3", "pip", ".venv/bin/")

# Commands run by another test, with why they are not run here. Keys are the commands as
# written (compared after shlex normalisation).
ELSEWHERE = {
    "python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e . && "
    ".venv/bin/capframe run configs/navigation-quick.toml --out runs/quick":
        ("tests/integration/test_docs_commands.py::test_first_readme_command_in_a_fresh_clone",
         "verbatim, in a git clone with a new virtual environment"),
    "python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e '.[test]' && "
    ".venv/bin/python -m pytest -q":
        ("tests/integration/test_docs_commands.py::test_the_test_command_is_what_ci_runs",
         "it is .ci/run, verbatim: CI runs it"),
    ".venv/bin/pip install -q -c constraints.txt -e '.[dqn]'":
        ("tests/integration/test_docs_commands.py::test_the_test_extra_covers_the_dqn_extra",
         "CI installs the test extra, which holds every package of the dqn extra"),
    "pip install -e my-plugin":
        ("tests/integration/test_example_plugin.py::test_the_guide_alone_makes_an_installable_plugin",
         "writes the guide's files and installs them into a fresh environment"),
    "capframe check task doorbell":
        ("tests/integration/test_plugin_guide.py::test_guide_task_registers_and_passes_the_kit",
         "the guide's task only exists once the guide's files are written"),
    "capframe sweep sweeps/threshold.toml --out runs/threshold --executor ray":
        ("tests/integration/test_sweep_ray.py::test_ray_gives_the_local_executors_sweep_csv",
         "starts a Ray of its own (seconds) and compares it with the local executor"),
    "capframe sweep sweeps/threshold.toml --out runs/threshold --executor ray --address auto":
        ("tests/integration/test_sweep_ray.py::test_a_head_reached_through_address_survives_a_killed_worker",
         "needs a running Ray head: the test starts one on loopback and reaches it by address"),
    "ray start --head --port=6379 --num-cpus=16":
        ("tests/integration/test_sweep_ray.py::test_a_head_reached_through_address_survives_a_killed_worker",
         "its fixture starts a head so, on loopback, on a free port, and stops it"),
    "ray start --address=HEAD_IP:6379 --num-cpus=16":
        ("tests/integration/test_sweep_ray.py::test_a_head_reached_through_address_survives_a_killed_worker",
         "a second machine; the test's head is one node on loopback"),
    "capframe run my.toml --out runs/my":
        ("tests/integration/test_example_plugin.py::test_the_guide_alone_makes_an_installable_plugin",
         "runs an experiment with the guide's plugin by name"),
}

TRIALS, EPISODES, EARLY, PRETRAIN = 1, 6, 3, 10
REDUCE_SET = [f"experiment.trials={TRIALS}", f"experiment.episodes={EPISODES}",
              f"pretrain.episodes={PRETRAIN}"]


def _norm(command: str) -> str:
    return shlex.join(shlex.split(command, comments=True))


def doc_commands() -> list[tuple[Path, int, str]]:
    """(page, line, command) for every command of every shell block, in page order."""
    found = []
    for page in PAGES:
        text = page.read_text()
        for m in re.finditer(r"^```(\w*)[^\n]*\n(.*?)^```", text, re.S | re.M):
            lang, body = m.group(1), m.group(2)
            start = text[:m.start()].count("\n") + 2
            lines = body.replace("\\\n", "  ").splitlines()
            if lang not in SHELL:
                for ln in lines:  # a command hidden in an untagged block would escape the check
                    assert not ln.startswith(COMMAND_WORDS), (
                        f"{page.relative_to(ROOT)}:{start}: shell command in a ```{lang} block: "
                        f"tag it ```sh so that the docs check sees it: {ln}")
                continue
            for i, ln in enumerate(lines):
                if ln.strip() and shlex.split(ln, comments=True):
                    found.append((page, start + i, _norm(ln)))
    return found


ELSEWHERE_NORM = {_norm(k): v for k, v in ELSEWHERE.items()}


def test_every_command_is_executed_or_accounted_for():
    commands = doc_commands()
    assert len(commands) > 30  # the parser found the blocks
    unknown = [f"{p.relative_to(ROOT)}:{n}: {c}" for p, n, c in commands
               if c not in ELSEWHERE_NORM and not _runnable(c)]
    assert not unknown, ("commands in the docs that this check neither runs nor lists in "
                         "ELSEWHERE:\n" + "\n".join(unknown))
    stale = set(ELSEWHERE_NORM) - {c for _, _, c in commands}
    assert not stale, f"ELSEWHERE lists commands no page has any more: {stale}"


def test_the_tests_named_in_elsewhere_exist():
    for where, _ in ELSEWHERE.values():
        path, name = where.split("::")
        assert re.search(rf"^def {name}\(", (ROOT / path).read_text(), re.M), where


def _runnable(command: str) -> bool:
    words = shlex.split(command)
    if words[0] == "capframe":
        return words[1] in {"run", "pretrain", "plot", "plugins", "check", "sweep"}
    return words[0] == "python" and words[1].startswith("experiments/")


# --- executing them ----------------------------------------------------------------------

def _shrink(src: Path, dst: Path) -> None:
    """A copy of a config with one trial, a few episodes, a short pre-training and (DQN) a
    gradient step every 16 environment steps."""
    section, out = "", []
    for line in src.read_text().splitlines():
        s = line.strip()
        if s.startswith("["):
            section = s.strip("[]")
        key = s.split("=")[0].strip() if "=" in s and not s.startswith("#") else ""
        new = {("experiment", "trials"): TRIALS, ("experiment", "episodes"): EPISODES,
               ("experiment", "early_episodes"): EARLY,
               ("pretrain", "episodes"): PRETRAIN, ("pretrain", "random_episodes"): 4 * PRETRAIN,
               ("learner", "train_freq"): 16}.get((section, key))  # DQN: fewer gradient steps
        out.append(f"{key} = {new}" if new is not None else line)
    dst.write_text("\n".join(out) + "\n")


def _shrink_sweep(src: Path, dst: Path) -> None:
    """A copy of a sweep file (its base: the shrunk config of the same name) with its
    first seed and at most two values of each key (two points of a list)."""
    import json

    data = tomllib.loads(src.read_text())
    lines = [f"base = {json.dumps(data['base'])}"]
    if "seeds" in data:
        lines.append(f"seeds = {json.dumps(data['seeds'][:1])}")
    for table in ("set", "grid"):
        if table in data:
            lines.append(f"[{table}]")
            lines += [f"{json.dumps(k)} = {json.dumps(v[:2] if table == 'grid' else v)}"
                      for k, v in data[table].items()]
    for point in data.get("points", [])[:2]:
        lines.append("[[points]]")
        lines += [f"{json.dumps(k)} = {json.dumps(v)}" for k, v in point.items()]
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text("\n".join(lines) + "\n")


def _load_script(path: Path):
    spec = importlib.util.spec_from_file_location(f"_docs_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fewer_bank_check_episodes(monkeypatch) -> None:
    """Pre-training ends by scoring every policy with every person on 100 greedy episodes
    (the bank's greedy returns), whatever the pre-training size: 27,200 episodes for the
    Scavenger Hunt's 17 policies. Here 2 episodes each do."""
    from capframe import experiment

    quality = getattr(experiment, "bank_quality", None)
    if quality is not None:
        monkeypatch.setattr(experiment, "bank_quality",
                            lambda *a, **kw: quality(*a, **{**kw, "episodes": 2}))


def _execute(command: str, work: Path, monkeypatch) -> None:
    words = shlex.split(command)
    args = []
    for w in words:
        if w.startswith("configs/"):
            w = str(work / w)  # the shrunk copy
        elif w.startswith("sweeps/"):
            _shrink_sweep(ROOT / w, work / w)  # its base: ../configs/, shrunk
            w = str(work / w)
        if any(ch in w for ch in "*?"):
            args += sorted(glob.glob(w)) or [w]
        else:
            args.append(w)
    if args[0] == "capframe":
        args = args[1:]
        if args[0] in {"run", "pretrain"}:
            for kv in REDUCE_SET:
                args += ["--set", kv]
            if args[0] == "run" and "--no-plots" not in args:
                args.append("--no-plots")
        result = CliRunner().invoke(capframe_cli, args, catch_exceptions=True)
        assert result.exit_code == 0, (f"{command}\nexit {result.exit_code}\n{result.output}"
                                       f"\n{result.exception!r}")
        return
    script, argv = ROOT / args[1], args[2:]
    for i, a in enumerate(argv):
        if a == "--trials":
            argv[i + 1] = str(TRIALS)
        if a == "--seeds":
            j = i + 1
            while j < len(argv) and argv[j].isdigit():
                j += 1
            argv[i + 1:j] = argv[i + 1:i + 2]  # one seed
            break
    if "--configs" in script.read_text() and "--configs" not in argv:
        argv += ["--configs", str(work / "configs")]  # a script that reads configs/ itself
    mod = _load_script(script)
    try:
        if "argv" in mod.main.__code__.co_varnames[:mod.main.__code__.co_argcount]:
            mod.main(argv)
        else:
            monkeypatch.setattr(sys, "argv", [str(script), *argv])
            mod.main()
    except SystemExit as e:
        assert e.code in (None, 0), f"{command}: exit {e.code}"


def _uses_dqn(command: str) -> bool:
    """A DQN learner (or a DQN run's output): minutes here even at the reduced size, so
    these run with ``pytest -m slow`` (``test_the_dqn_commands_of_each_page_run``)."""
    return any(s in command for s in ("navigation-dqn", "learner.name=dqn", "runs/dqn/",
                                      "rep-conditioned"))


PAGES_WITH_COMMANDS = sorted({p for p, _, c in doc_commands() if _runnable(c)
                              and c not in ELSEWHERE_NORM})


@pytest.mark.parametrize("page", PAGES_WITH_COMMANDS, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_commands_of_each_page_run(page, tmp_path, monkeypatch):
    _run_page(page, tmp_path, monkeypatch, with_dqn=False)


@pytest.mark.slow
@pytest.mark.parametrize("page", sorted({p for p, _, c in doc_commands() if _runnable(c)
                                         and c not in ELSEWHERE_NORM and _uses_dqn(c)}),
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_the_dqn_commands_of_each_page_run(page, tmp_path, monkeypatch):
    _run_page(page, tmp_path, monkeypatch, with_dqn=True)


def _run_page(page, tmp_path, monkeypatch, with_dqn):
    work = tmp_path / "work"
    (work / "configs").mkdir(parents=True)
    for cfg in (ROOT / "configs").glob("*.toml"):
        _shrink(cfg, work / "configs" / cfg.name)
    monkeypatch.chdir(work)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setattr(sys, "path", [str(ROOT / "experiments"), *sys.path])
    _fewer_bank_check_episodes(monkeypatch)
    for p, line, command in doc_commands():
        if (p == page and _runnable(command) and command not in ELSEWHERE_NORM
                and (with_dqn or not _uses_dqn(command))):
            _execute(command, work, monkeypatch)


# --- the commands listed as run elsewhere ------------------------------------------------

def test_the_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    command = next(c for c in ELSEWHERE if "pytest" in c)
    assert command in readme and command in ci


def test_the_test_extra_covers_the_dqn_extra():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    assert set(extras["dqn"]) <= set(extras["test"])


def test_first_readme_command_in_a_fresh_clone(tmp_path):
    """The README's first command, verbatim, in a clone: a new venv, pip install, the run."""
    command = next(c for c in ELSEWHERE if "runs/quick" in c)
    assert command in (ROOT / "README.md").read_text()
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("CAPFRAME_", "VIRTUAL_ENV", "PYTHON"))}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["PIP_ROOT_USER_ACTION"] = "ignore"
    proc = subprocess.run(command, shell=True, cwd=clone, env=env, capture_output=True,
                          text=True, timeout=600, check=False)
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}"
    for name in ("returns.csv", "estimates.csv", "summary.json", "manifest.json",
                 "returns.png", "estimates.png"):
        assert (clone / "runs" / "quick" / name).exists(), name


# --- links --------------------------------------------------------------------------------

def test_relative_links_point_to_files():
    bad = []
    for page in PAGES:
        text = page.read_text()
        assert "DESIGN.md" not in text, f"{page.relative_to(ROOT)} mentions DESIGN.md"
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            assert "shared" not in Path(target).parts, f"{page}: links into shared/: {target}"
            path = (page.parent / target.split("#")[0]).resolve()
            if not path.exists():
                bad.append(f"{page.relative_to(ROOT)}: {target}")
    assert not bad, "broken relative links:\n" + "\n".join(bad)
