"""``capframe`` command line: plugins | pretrain | run | sweep | plot | check."""

from __future__ import annotations

import sys
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import click

from capframe.errors import CapframeError, ConfigError, PluginError, UnknownComponentError

EXIT_USAGE = 2


def _fail(exc: Exception) -> None:
    click.echo(f"error: {exc}", err=True)
    usage = (ConfigError, UnknownComponentError, PluginError)
    sys.exit(EXIT_USAGE if isinstance(exc, usage) else 1)


def _what_is_kept(out) -> str:
    from capframe.rundir import RunDir

    if RunDir(out).is_run():
        return (f"the finished trials are kept in {Path(out) / 'parts'}; run the same "
                "command with --resume to finish")
    return "the run had not started its trials; run the same command again"


def _system_failure(exc, what: str) -> None:
    """The machine failed the run (a full disk, a worker killed by the system): one line,
    exit 1."""
    if isinstance(exc, OSError):
        from capframe.rundir import os_reason

        cause = f"{exc.filename or 'a file'}: {os_reason(exc)}"
    else:
        cause = "a worker process died (killed by the system, out of memory?)"
    click.echo(f"error: {cause}; {what}", err=True)
    sys.exit(1)


def _interrupted(exc, what: str) -> None:
    """One line and exit 128 + signal number (SIGTERM 143, SIGINT 130)."""
    click.echo(f"error: interrupted by {exc}: {what}", err=True)
    sys.exit(exc.exit_code)


def _guarded(progress, kept, work):
    """``work()`` with the progress display closed before any message: a config error
    exits 2, a stop by signal 128 + its number, a machine failure 1 (``kept()`` says what
    is kept)."""
    from capframe.workers import Interrupted

    try:
        return work()
    except CapframeError as exc:
        progress.close()
        _fail(exc)
    except Interrupted as exc:
        progress.close()
        _interrupted(exc, kept())
    except (OSError, BrokenProcessPool) as exc:
        progress.close()
        _system_failure(exc, kept())
    finally:
        progress.close()


@click.group()
@click.version_option(package_name="capframe")
def main() -> None:
    """Estimate a person's capabilities online through reinforcement learning."""


@main.command()
def plugins() -> None:
    """List every discovered component by kind, with its distribution and version."""
    from capframe.plugins import get_registry
    from capframe.registry import KINDS

    try:
        reg = get_registry()
    except CapframeError as exc:
        _fail(exc)
    for kind in KINDS:
        click.echo(f"{kind}:")
        for spec in reg.all(kind):
            extra = f" [gymnasium: {spec.gym_id}]" if spec.gym_id else ""
            click.echo(f"  {spec.name:<14} {spec.description}{extra}")
            click.echo(f"  {'':<14} from {spec.provider}")
    for provider, cause in reg.broken:
        click.echo(f"broken plugin: {provider}: {cause}", err=True)
    from capframe.diagnostics import registration_problems

    for problem in registration_problems():
        click.echo(f"warning: {problem}", err=True)
    for kind, name in reg.conflicts:
        click.echo(f"conflict: {reg.conflict_message(kind, name)}", err=True)


def parse_overrides(items) -> dict:
    """``--set KEY=VALUE`` items -> ``{key: value}``, each value read as TOML (a string if
    it is not TOML)."""
    import tomllib

    parsed = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. experiment.trials=3")
        key, value = item.split("=", 1)
        try:
            parsed[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            parsed[key] = value
    return parsed


def _load(config: str, overrides: tuple[str, ...]):
    from capframe.config import load_config

    return load_config(config, overrides=parse_overrides(overrides))


SET_OPTION = click.option("--set", "overrides", multiple=True,
                          help="Override a config key: a.b=value.")
QUIET_OPTION = click.option("--quiet", is_flag=True,
                            help="No progress display or progress lines.")


@main.command()
@click.argument("config", type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Bank file to write (default: CONFIG-STEM.bank.npz in the current folder).")
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="Worker processes (0: one per CPU).")
@SET_OPTION
@QUIET_OPTION
def pretrain(config: str, out: str | None, workers: int | None, overrides, quiet) -> None:
    """Pre-train the policy bank of CONFIG and save it (.npz + JSON manifest)."""
    import time

    from capframe.experiment import pretrain as do_pretrain
    from capframe.progress import make_progress
    from capframe.rundir import check_writable
    from capframe.workers import stop_on_signals

    progress = make_progress(quiet)
    t0 = time.perf_counter()
    path = Path(out or Path(config).with_suffix(".bank.npz").name)

    def work():
        cfg = _load(config, overrides)
        check_writable(path)  # before, not after, the pre-training
        with stop_on_signals():
            do_pretrain(cfg, workers, progress).save(path)

    _guarded(progress, lambda: "pre-training stopped, no bank saved", work)
    click.echo(f"saved {path} and {path.name}.json ({time.perf_counter() - t0:.1f} s)")


@main.command()
@click.argument("config", type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False), required=True,
              help="Output folder.")
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="Worker processes (default: the config's; 0: one per CPU).")
@click.option("--resume", is_flag=True, help="Finish an interrupted run in --out.")
@click.option("--bank", type=click.Path(dir_okay=False), default=None,
              help="Use this pre-trained bank instead of pre-training.")
@click.option("--no-plots", is_flag=True, help="Skip the PNG plots.")
@click.option("--force", is_flag=True,
              help="Write into an --out that holds files capframe did not write (a "
                   "finished or interrupted run there is still refused: --resume).")
@click.option("--allow-large", is_flag=True,
              help="Run even when the estimated memory exceeds half of this machine's.")
@SET_OPTION
@QUIET_OPTION
def run(config, out, workers, resume, bank, no_plots, force, allow_large, overrides,
        quiet) -> None:
    """Run the experiment of CONFIG: trials x combinations x agents."""
    from capframe.experiment import run_experiment
    from capframe.progress import make_progress

    progress = make_progress(quiet)
    summary = _guarded(progress, lambda: _what_is_kept(out), lambda: run_experiment(
        _load(config, overrides), out, workers=workers, resume=resume, bank_path=bank,
        plots=not no_plots, force=force, allow_large=allow_large, log=progress.log,
        progress=progress))
    click.echo(format_summary(summary))


def format_summary(summary: dict) -> str:
    lines = [f"{'agent':<9} {'early return':>16} {'all episodes':>16} {'last 10%':>16}"
             f"  absent<d  present>=d"]
    for agent, s in summary["agents"].items():
        def f(key):
            m, h = s[key]
            return f"{m:8.2f} ± {h:5.2f}"
        e = s.get("estimates")
        est = (f"  {e['final_correct_absent']:8.2f}  {e['final_correct_present']:10.2f}"
               if e and e["final_correct_absent"] is not None else "")
        lines.append(f"{agent:<9} {f('early_mean'):>16} {f('all_mean'):>16} "
                     f"{f('last_mean'):>16}{est}")
    if "wall_time_s" in summary:
        w = summary["wall_time_s"]
        lines.append(f"wall time {w['total']} s (pre-training {w['pretrain']} s, "
                     f"online {w['online']} s, {w['workers']} workers)")
    return "\n".join(lines)


@main.command()
@click.argument("sweep_file", type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False), required=True,
              help="Output folder: a run directory per point, sweep.csv, sweep.png.")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local",
              show_default=True, help="Where the points run.")
@click.option("--address", default=None,
              help="Ray only: auto (the running cluster) or HOST:PORT of a Ray head; "
                   "without it a local Ray with --workers CPUs.")
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="Worker processes, each running a chunk of a point's trials at a time "
                   "(0 or unset: one per CPU; Ray: the CPUs of the local Ray).")
@click.option("--resume", is_flag=True, help="Finish an interrupted sweep in --out.")
@click.option("--no-plots", is_flag=True, help="Skip sweep.png.")
@click.option("--allow-large", is_flag=True,
              help="Run points even when one's estimated memory exceeds half of this "
                   "machine's.")
@QUIET_OPTION
def sweep(sweep_file, out, executor, address, workers, resume, no_plots, allow_large,
          quiet) -> None:
    """Run every point of SWEEP_FILE (a base config, overrides, seeds) into --out."""
    from capframe.progress import make_progress
    from capframe.sweep import run_sweep

    progress = make_progress(quiet)
    result = _guarded(
        progress, lambda: f"the finished points are kept in {out}; run the same command "
                          "with --resume to finish",
        lambda: run_sweep(sweep_file, out, executor=executor, workers=workers,
                          address=address, resume=resume, progress=progress,
                          plots=not no_plots, allow_large=allow_large))
    click.echo(f"wrote {result.csv}" + (f" and {result.figure}" if result.figure else "")
               + f" ({result.wall_s:.1f} s)")
    if result.failed:
        click.echo(f"error: {len(result.failed)} point(s) failed:", err=True)
        for line in result.failed:
            click.echo(f"  {line}", err=True)
        sys.exit(1)


@main.command()
@click.argument("out", type=click.Path(file_okay=False, exists=True))
def plot(out) -> None:
    """Re-draw the plots of a finished run in OUT."""
    import json

    from capframe.config import config_from_mapping
    from capframe.experiment import make_task
    from capframe.plotting import plot_all

    path = Path(out) / "manifest.json"
    try:
        try:
            manifest = json.loads(path.read_bytes())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: not a readable manifest of a finished run ({exc})"
                              ) from None
        if not isinstance(manifest, dict) or not isinstance(manifest.get("config"), dict):
            raise ConfigError(f"{path}: has no \"config\" table; is {out} a finished "
                              "capframe run?")
        cfg = config_from_mapping(manifest["config"], source=str(path))
        for p in plot_all(Path(out), cfg, make_task(cfg).capability_space):
            click.echo(str(p))
    except CapframeError as exc:
        _fail(exc)
    except (OSError, KeyError, ValueError, IndexError) as exc:
        _fail(ConfigError(f"{out}: cannot plot its CSVs ({type(exc).__name__}: {exc}); are "
                          "they a finished capframe run's?"))


@main.command()
@click.argument("kind", type=click.Choice(["task", "learner", "evidence", "capability-model"]))
@click.argument("name")
@click.option("--task", "task_name", default="navigation", show_default=True,
              help="For evidence sources: the task (and a small pre-trained bank) to score on.")
def check(kind, name, task_name) -> None:
    """Run the conformance kit (capframe.testing) on a registered component."""
    from capframe import testing
    from capframe.plugins import get_registry

    try:
        reg = get_registry()
        spec = reg.get(kind, name)
        if kind == "task":
            report = testing.check_task(spec)
        elif kind == "learner":
            report = testing.check_learner(spec)
        elif kind == "capability-model":
            report = testing.check_capability_model(spec)
        else:
            from capframe.config import config_from_mapping
            from capframe.experiment import pretrain as do_pretrain

            cfg = config_from_mapping({"task": {"name": task_name},
                                       "pretrain": {"episodes": 200}}, reg)
            report = testing.check_evidence_source(spec, reg.get("task", task_name),
                                                   do_pretrain(cfg, workers=1))
    except CapframeError as exc:
        _fail(exc)
    except AssertionError as exc:
        click.echo(f"FAILED: {exc}", err=True)
        sys.exit(1)
    for line in report:
        click.echo(f"ok  {line}")


if __name__ == "__main__":  # pragma: no cover
    main()
