"""The knobs that docs/knobs.md had found unmeasured, each run at its default and at one to
three other values (docs/knobs.md, "The knobs that were unmeasured").

Each group is one config at one scale. Its ``default`` run pre-trains a bank; every other
run of the group changes one key with ``--set`` (two where the keys only work together,
such as ``agent.epsilon_final`` with ``agent.epsilon_decay_episodes``) and loads that bank
with ``--bank``, unless the key changes pre-training (``pretrain.*``, ``task.*``,
``learner.*``, ``seed``): then it pre-trains its own (``own bank``). A ``reference`` run
(``seed=1``, ``learner.seed=1``) changes only the seed, as a yardstick for noise. Every run is an
ordinary ``capframe run`` subprocess into ``OUT/<group>/<run>``; a run whose
``summary.json`` is there is not run again, so an interrupted sweep resumes.

Per run, the table has the early return of ``rlc`` and ``rlc-kexp`` (``summary.json``'s
``early_mean``, ± its 95 % interval), the share of runs right at the end for present and
absent capabilities (``final_correct_present`` / ``final_correct_absent``), the median
evidence pairs until right for good (``median_steps_until_right_for_good``), the lowest final
marginal of a present and the highest of an absent capability over both agents (the last
``probability`` of each run in ``estimates.csv``), the largest difference of a final marginal
from the default's (same agent, trial, person and capability), whether ``returns.csv`` and
``estimates.csv`` are byte for byte the group default's (``same``, ``returns same`` or
``differ``), and the run's wall time (``wall_time_s.total``, pre-training included where the
run has its own bank).

Run: ``python experiments/knobs.py run --out runs/knobs [--groups navigation ...]
[--knobs agent.advice_decay ...] [--runs agent.advice_decay=200 ...] [--set KEY=VALUE ...]``
(``--set`` goes after each run's own keys, for smaller smoke runs), then
``python experiments/knobs.py table runs/knobs``; ``run`` also writes ``knobs.md`` and
``knobs.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import attrs

from capframe.results import read_estimates

ROOT = Path(__file__).resolve().parents[1]
AGENTS = ("rlc", "rlc-kexp")
ONLY_RLC = 'experiment.agents=["rlc", "rlc-kexp"]'  # rl has no estimate; its seeds are its own
UNIFORM = "[" + ", ".join([repr(1 / 6)] * 6) + "]"
FILES = ("returns.csv", "estimates.csv")
COMMANDS = "commands.json"
"""Under ``--out``: each run folder's command as it was run (with ``--set`` additions)."""


@attrs.frozen
class Run:
    knob: str
    """The knob(s) the run measures (``reference`` for a noise yardstick)."""
    sets: tuple[str, ...]
    """``--set`` items that differ from the group's default."""
    own_bank: bool = False
    label: str = ""
    """The run's folder name; default: its ``--set`` items joined by ``+`` (commas as ``-``,
    quotes, brackets and spaces dropped)."""

    @property
    def name(self) -> str:
        return self.label or re.sub(r"[^A-Za-z0-9._=+-]", "", "+".join(self.sets).replace(",", "-"))


@attrs.frozen
class Group:
    name: str
    config: str
    scale: tuple[str, ...]
    """``--set`` items of every run of the group (its scale)."""
    runs: tuple[Run, ...]
    bank_from: str | None = None
    """Another group whose default's bank this group's default loads (same task, learner
    and pre-training, another estimator)."""


def _runs(knob: str, *values, own: bool = False, key: str | None = None) -> list[Run]:
    return [Run(knob, (f"{key or knob}={v}",), own) for v in values]


def _bank(knob: str, *values) -> list[Run]:
    return _runs(knob, *values, own=True)


NAVIGATION = Group("navigation", "configs/navigation-quick.toml", (ONLY_RLC,), tuple(
    [Run("reference", ("seed=1",), True),
     Run("agent.epsilon_final", ("agent.epsilon_final=0.1", "agent.epsilon_decay_episodes=300")),
     Run("agent.epsilon_decay_episodes",
         ("agent.epsilon_final=0.1", "agent.epsilon_decay_episodes=100")),
     Run("agent.epsilon_final", ("agent.epsilon_final=0.0", "agent.epsilon_decay_episodes=300")),
     *_runs("agent.advice_decay", 200, 20000),
     *_runs("evidence.alpha", 0.1, 10, key="evidence.0.alpha"),
     *_runs("evidence.beta", 0.1, 10, key="evidence.0.beta"),
     *_runs("evidence.strength", 10, 1000, key="evidence.0.strength"),
     Run("evidence.reward", ('evidence.0.model="counts"',)),
     Run("evidence.reward", ('evidence.0.model="counts"', "evidence.0.reward=false")),
     *_runs("evidence.mixture", 0.01, 0.2, key="evidence.1.mixture"),
     Run("evidence.likelihood", ('evidence.1.likelihood="epsilon-greedy"',)),
     Run("evidence.min_state_visits", ("evidence.1.min_state_visits=100",)),
     *_bank("task.max_steps", 30, 200),
     *_bank("pretrain.epsilon_start", 0.5),
     *_bank("pretrain.epsilon_end", 0.01, 0.3),
     *_bank("pretrain.random_episodes", 3000, 48000),
     *_bank("learner.initial_value", -50, 50)]))

PAPER = Group("navigation-paper", "configs/navigation-quick-paper.toml", (ONLY_RLC,), tuple(
    [Run("evidence.likelihood", ('evidence.0.likelihood="epsilon-greedy"',)),
     *[Run("evidence.tolerance", ('evidence.0.likelihood="epsilon-greedy"',
                                  f"evidence.0.tolerance={t}")) for t in (1, 5)],
     Run("evidence.tolerance", ("evidence.0.tolerance=5",)),
     *_runs("evidence.mixture", 0.01, 0.2, key="evidence.0.epsilon"),  # the config's old name
     *_runs("evidence.min_state_visits", 10, 100, key="evidence.0.min_state_visits")]),
    bank_from="navigation")

MANIPULATION = Group("manipulation", "configs/manipulation-quick.toml",
                     (ONLY_RLC, "experiment.trials=10"), tuple(
    [Run("reference", ("seed=1",), True),
     Run("evidence.reward", ("evidence.0.reward=false",)),
     *_runs("evidence.alpha", 0.1, 10, key="evidence.0.alpha"),
     *_runs("evidence.beta", 0.1, 10, key="evidence.0.beta"),
     *_bank("task.max_steps", 25, 100)]))

ROOMS = {"red_ball_rooms": ("uniform", UNIFORM),
         "chickpeas_rooms": ("room0-half", "[0.5, 0.1, 0.1, 0.1, 0.1, 0.1]"),  # default uniform
         "breadsticks_rooms": ("uniform", UNIFORM), "speaker_rooms": ("uniform", UNIFORM)}

HUNT = Group("scavenger-hunt", "configs/scavenger-hunt-quick.toml",
             (ONLY_RLC, "experiment.trials=10"), tuple(
    [Run("reference", ("seed=1",), True),
     Run("evidence.reward", ("evidence.0.reward=false",)),
     *_bank("task.max_steps", 60, 200, 40),  # a tour takes 34 to 58 steps
     *_bank("task.lag_m", 3, 10),
     *_bank("task.catch_up_m", 2, 10),
     *[Run(f"task.{k}", (f"task.{k}={v}",), True, f"task.{k}={n}") for k, (n, v) in
       ROOMS.items()],
     *[Run(f"task.{k}", (f"person.task.{k}={v}",), False, f"person.task.{k}={n}") for
       k, (n, v) in ROOMS.items()]]))

DQN_SCALE = (ONLY_RLC, "experiment.trials=3", "experiment.episodes=150", "pretrain.episodes=1000")

DQN = Group("dqn", "configs/navigation-dqn.toml", DQN_SCALE, tuple(
    [Run("reference", ("learner.seed=1",), True),
     *_bank("learner.lr", 0.0001, 0.003),
     *_bank("learner.target_update", 100, 2000),
     *_bank("learner.train_freq", 8, 2),
     *_bank("learner.hidden", "[32, 32]", "[128, 128]"),
     *_bank("learner.batch_size", 128),
     *_bank("learner.buffer_size", 5000),
     *_bank("learner.huber_delta", 10),
     *_bank("learner.max_grad_norm", 0),
     *_bank("learner.features", '"one-hot"')]))

CONDITIONED = Group("dqn-conditioned", "configs/navigation-dqn.toml",
                    (*DQN_SCALE, 'learner.name="dqn-conditioned"'),
                    tuple(_bank("learner.unknown_fraction", 0.05, 0.5)))

GROUPS = (NAVIGATION, PAPER, MANIPULATION, HUNT, CONDITIONED, DQN)


def bank(group: Group, out: Path) -> Path:
    """The bank every run of the group without its own loads."""
    return out / (group.bank_from or group.name) / "default" / "bank.npz"


def command(group: Group, run: Run | None, out: Path, extra=()) -> list[str]:
    """The ``capframe run`` of one run (``run=None``: the group's default)."""
    target = out / group.name / (run.name if run else "default")
    cmd = ["capframe", "run", group.config, "--out", str(target), "--workers", "1",
           "--no-plots"]
    if (run is None and group.bank_from) or (run is not None and not run.own_bank):
        cmd += ["--bank", str(bank(group, out))]
    for s in (*group.scale, *(run.sets if run else ()), *extra):
        cmd += ["--set", s]
    return cmd


def selected(groups, knobs, names=()) -> list[tuple[Group, list[Run]]]:
    """The groups named (all if none) with the runs of the knobs named and the runs named
    (folder names), all if neither is given."""
    out = []
    for g in GROUPS:
        if groups and g.name not in groups:
            continue
        runs = [r for r in g.runs if (not knobs and not names) or r.knob in knobs
                or r.name in names]
        if (knobs or names) and not runs:
            continue
        out.append((g, runs))
    return out


def run_all(out: Path, groups=(), knobs=(), extra=(), names=(), log=print) -> None:
    plan = selected(groups, knobs, names)
    needed = {g.bank_from for g, _ in plan if g.bank_from}
    plan = [(g, []) for g in GROUPS if g.name in needed and g.name not in
            {p.name for p, _ in plan}] + plan  # a borrowed bank's default runs first
    for group, runs in plan:
        for run in (None, *runs):
            cmd = command(group, run, out, extra)
            target = Path(cmd[cmd.index("--out") + 1])
            if (target / "summary.json").is_file():
                log(f"{target}: done before, skipped")
                continue
            if (target / "parts" / "config.sha256").is_file():
                cmd.append("--resume")
            res = subprocess.run([sys.executable, "-m", "capframe.cli", *cmd[1:]], cwd=ROOT,
                                 capture_output=True, text=True)
            if res.returncode != 0:
                raise SystemExit(f"{shlex.join(cmd)} failed ({res.returncode}):\n{res.stderr}")
            made = out / COMMANDS
            done = json.loads(made.read_text()) if made.is_file() else {}
            done[str(target)] = shlex.join(c for c in cmd if c != "--resume")
            made.write_text(json.dumps(done, indent=1))
            wall = json.loads((target / "summary.json").read_text())["wall_time_s"]["total"]
            log(f"{target}: {wall:.1f} s", flush=True)


def metrics(target: Path) -> dict:
    """One run's figures (see the module docstring)."""
    summary = json.loads((target / "summary.json").read_text())
    out = {"wall_s": summary["wall_time_s"]["total"]}
    greedy = summary.get("bank_greedy_returns") or {}  # the run's own bank only
    out["bank_own_person"] = {c: row[c] for c, row in greedy.items() if c in row}
    out["bank_random"] = greedy.get("random")
    for agent in AGENTS:
        s = summary["agents"][agent]
        e = s["estimates"]
        out[agent] = {"early": s["early_mean"], "present": e["final_correct_present"],
                      "absent": e["final_correct_absent"],
                      "median": e["median_steps_until_right_for_good"]}
    names = list(next(iter(summary["agents"][AGENTS[0]]["estimates"]["by_combination"]
                           .values()))["capability_right_at_end"])
    estimates = read_estimates(target, names)
    present, absent, final = [], [], {}
    for agent in AGENTS:
        for (trial, combo), seq in estimates[agent].items():
            has = set() if combo == "none" else set(combo.split("+"))
            for name, p in zip(names, seq[-1][1]):
                (present if name in has else absent).append(p)
                final[(agent, trial, combo, name)] = p
    out["lowest_present"] = min(present) if present else None
    out["highest_absent"] = max(absent) if absent else None
    out["final"] = final
    return out


def largest_change(final: dict, default: dict) -> float:
    """The largest difference between a run's final marginal and the default's, over the
    same (agent, trial, person, capability)."""
    return max(abs(p - default[key]) for key, p in final.items())


def _same(a: Path, b: Path) -> str:
    """``same`` (both CSVs byte for byte), ``returns same`` (returns.csv only) or ``differ``."""
    same = [(a / f).read_bytes() == (b / f).read_bytes() for f in FILES]
    return "same" if all(same) else "returns same" if same[0] else "differ"


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _small(v: float) -> str:
    """Four places, or two significant digits below 1e-4 (0 stays 0)."""
    return "0" if v == 0 else f"{v:.4f}" if v >= 1e-4 else f"{v:.1e}"


def _median(v) -> str:
    return "never" if v is None else f"{v:g}"


def rows(out: Path) -> list[dict]:
    """Every finished run under ``out``, group by group, the default first."""
    found = []
    made = out / COMMANDS
    done = json.loads(made.read_text()) if made.is_file() else {}
    for group in GROUPS:
        default = out / group.name / "default"
        if not (default / "summary.json").is_file():
            continue
        for run in (None, *group.runs):
            target = out / group.name / (run.name if run else "default")
            if not (target / "summary.json").is_file():
                continue
            found.append({"group": group.name, "run": run.name if run else "default",
                          "knob": run.knob if run else None,
                          "sets": list(run.sets) if run else [],
                          "own_bank": bool(run and run.own_bank),
                          "command": done.get(str(target),
                                              shlex.join(command(group, run, out))),
                          "same_as_default": None if run is None else _same(target, default),
                          **metrics(target)})
        finals = {r["run"]: r.pop("final") for r in found if r["group"] == group.name}
        for r in found:
            if r["group"] == group.name:
                r["largest_change"] = largest_change(finals[r["run"]], finals["default"])
    return found


def markdown(found: list[dict], out: Path) -> str:
    lines = []
    for group in GROUPS:
        mine = [r for r in found if r["group"] == group.name]
        if not mine:
            continue
        base = next(r for r in mine if r["run"] == "default")
        lines += [f"**{group.name}** (`{group.config}`; every run: "
                  + ", ".join(f"`{s}`" for s in group.scale) + "). Default: "
                  f"`{base['command']}`; each other row is that command with its `--out`, "
                  f"`--bank {bank(group, out)}` unless it says "
                  "own bank, and its `--set`:", "",
                  "| run | command | `rlc` / `rlc-kexp` early | right, present / absent:"
                  " `rlc`; `rlc-kexp` | median pairs until right, `rlc` / `rlc-kexp` | final "
                  "marginals: lowest present, highest absent | largest change of a final marginal "
                  "| CSVs as the default's | wall |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in mine:
            a, b = r[AGENTS[0]], r[AGENTS[1]]
            if r["run"] == "default":
                cmd, same = "above", "-"
            else:
                cmd = " ".join(f"`--set {s}`" for s in r["sets"])
                cmd += " (own bank)" if r["own_bank"] else ""
                cmd += "; reference" if r["knob"] == "reference" else ""
                same = r["same_as_default"]
            lines.append(
                f"| `{r['run']}` | {cmd} | "
                f"{a['early'][0]:.2f} ± {a['early'][1]:.2f} / "
                f"{b['early'][0]:.2f} ± {b['early'][1]:.2f} | "
                f"{_num(a['present'], '.2f')} / {_num(a['absent'], '.2f')}; "
                f"{_num(b['present'], '.2f')} / {_num(b['absent'], '.2f')} | "
                f"{_median(a['median'])} / {_median(b['median'])} | "
                f"{_num(r['lowest_present'], '.4f')} / {_num(r['highest_absent'], '.4f')} | "
                f"{'-' if r['run'] == 'default' else _small(r['largest_change'])} | "
                f"{same} | {r['wall_s']:.0f} s |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the sweep (skipping finished runs), write the table")
    r.add_argument("--out", required=True, type=Path)
    r.add_argument("--groups", nargs="*", default=[], choices=[g.name for g in GROUPS])
    r.add_argument("--knobs", nargs="*", default=[], help="only the runs of these knobs")
    r.add_argument("--runs", nargs="*", default=[],
                   help="and/or only these runs (their folder names)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="added to every run (after its own keys)")
    t = sub.add_parser("table", help="the Markdown table of the finished runs")
    t.add_argument("out", type=Path)
    a = ap.parse_args(argv)
    if not a.out.is_absolute() and Path.cwd().resolve() != ROOT:
        a.out = a.out.resolve()  # the runs' working folder is the repository's
    if a.cmd == "run":
        run_all(a.out, a.groups, a.knobs, a.set, a.runs)
        found = rows(a.out)
        (a.out / "knobs.json").write_text(json.dumps(found, indent=2))
        (a.out / "knobs.md").write_text(markdown(found, a.out))
        print(markdown(found, a.out))
    else:
        print(markdown(rows(a.out), a.out))


if __name__ == "__main__":
    main()
