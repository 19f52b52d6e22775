"""A sweep's unit of work: a chunk of one point's trials. Executors run chunks anywhere
(:func:`chunk_job` writes the chunk's parts in a temporary folder and sends them back as
bytes); :class:`Driver`, in the sweep's process, installs each chunk's parts into the
point's run directory and, once a point has all of them, assembles it with an ordinary
``capframe run --resume`` that finds every trial done (it verifies each part, merges the
CSVs, writes the summary and manifest; a part that does not verify it runs again)."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

from capframe.checkpoint import atomic_write_bytes
from capframe.sweep.plan import PointPlan, bank_path
from capframe.sweep.spec import describe

TASKS_PER_CPU = 4
"""A sweep is cut into about this many chunks per CPU (whole points where they are fewer),
so that a slow chunk does not leave the other CPUs idle at the end."""


def chunk_job(cfg, bank_file: str | None, trials: tuple[int, ...], allow_large: bool = False
              ) -> tuple[str, object]:
    """Run ``trials`` of a point: ``("ok", {"parts/NAME": bytes})`` or ``("failed",
    message)``."""
    from capframe.experiment import run_experiment
    from capframe.sweep.execute import failure_message, read_files

    with tempfile.TemporaryDirectory(prefix="capframe-chunk-") as d:
        try:
            run_experiment(cfg, d, workers=1, bank_path=bank_file, plots=False,
                           allow_large=allow_large, log=lambda m: None,
                           only_trials=set(trials))
        except Exception as exc:  # noqa: BLE001  (a plugin's failure fails its point alone)
            return "failed", failure_message(exc)
        return "ok", {k: v for k, v in read_files(Path(d)).items() if k.startswith("parts/")}


def split(trials: int, per: int) -> list[tuple[int, ...]]:
    return [tuple(range(i, min(i + per, trials))) for i in range(0, trials, per)]


class Driver:
    """The chunks still to run, and what to do with each one that comes back."""

    def __init__(self, out: Path, plans: list[PointPlan], cpus: int,
                 failed_banks: dict[str, str] | None = None, allow_large: bool = False):
        from capframe.sweep.execute import done_summary

        self.out, self.results, self.chunks = Path(out), {}, []
        self.allow_large = allow_large
        self.left: dict[str, int] = {}
        self.failed: dict[str, str] = {}
        live = []
        for p in plans:
            if p.cfg is None:
                self.results[p.point.name] = ("failed", p.error)
            elif p.bank_key in (failed_banks or {}):
                self.results[p.point.name] = (
                    "failed", f"pre-training its bank failed: {failed_banks[p.bank_key]}")
            elif (s := done_summary(self.run_dir(p))) is not None:
                self.results[p.point.name] = ("ok", s)
            else:
                live.append(p)
        total = sum(p.cfg.experiment.trials for p in live)
        per = max(1, math.ceil(total / (TASKS_PER_CPU * max(1, cpus))))
        for p in live:
            todo = [c for c in split(p.cfg.experiment.trials, per) if not self._have(p, c)]
            self.left[p.point.name] = len(todo)
            self.chunks += [(p, c) for c in todo]
        self.ready = [p for p in live if not self.left[p.point.name]]
        """Points whose every chunk is on disk already (an interrupted assembly)."""

    def run_dir(self, p: PointPlan) -> Path:
        return self.out / "runs" / p.point.name

    def bank_file(self, p: PointPlan) -> str | None:
        return str(bank_path(self.out, p.bank_key)) if p.bank_key else None

    def _have(self, p: PointPlan, trials) -> bool:
        """Whether these trials' parts are all in the point's run directory (--resume)."""
        from capframe.experiment import combinations, make_task
        from capframe.rundir import RunDir

        rd, combos = RunDir(self.run_dir(p)), combinations(p.cfg, make_task(p.cfg)
                                                           .capability_space)
        return all(rd.part(t, c).with_suffix(".part.json").is_file()
                   for t in trials for c in combos)

    def finish(self, p: PointPlan, status: str, payload) -> str | None:
        """A chunk of ``p`` came back: install its parts; the point's note once it is done
        (assembled, or failed), else None."""
        name = p.point.name
        if status == "ok":
            for rel, data in sorted(payload.items(),
                                    key=lambda kv: kv[0].endswith(".part.json")):
                atomic_write_bytes(self.run_dir(p) / rel, data)  # the manifests last
        else:
            self.failed.setdefault(name, str(payload))
        self.left[name] -= 1
        if self.left[name]:
            return None
        return self.assemble(p)

    def assemble(self, p: PointPlan) -> str:
        from capframe.sweep.execute import point_job

        name = p.point.name
        if name in self.failed:
            self.results[name] = ("failed", self.failed[name])
        else:
            self.results[name] = point_job(p.cfg, self.bank_file(p), str(self.run_dir(p)),
                                           resume=True, allow_large=self.allow_large)
        return f"{describe(p.point)}: {self.results[name][0]}"
