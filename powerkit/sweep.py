"""Several runs from one command: the cells of a manifest's ``sweep:`` grid, or several
manifests (a study), run in-process one after another.

Every cell is validated before the first one starts, so a typo in the last cell costs
nothing. Cells share the stage cache: a dataset or ensemble whose inputs are identical
(another sampler, another agent setting) is copied, not recomputed. A cell whose
``results.json`` already exists for the same manifest is skipped, so a study that was
interrupted resumes by running the same command again.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Sequence

from powerkit.errors import PowerkitError
from powerkit.manifest import ManifestError, Problem, ResolvedManifest, check_manifest


@dataclass(frozen=True)
class PlannedRun:
    manifest: Path
    cell: str  # "" for a manifest without a sweep
    values: dict
    resolved: ResolvedManifest
    run_dir: Path


@dataclass(frozen=True)
class RunPlan:
    root: Path
    runs: list[PlannedRun]
    single: bool  # one manifest without a sweep: its run directory is ``root`` itself
    warnings: list[Problem] = field(default_factory=list)  # of every manifest, as validate reports them

    def print(self) -> None:
        """One line per run (plain text: directories are long and must not be wrapped)."""
        print(f"{len(self.runs)} run(s) under {self.root}:")
        for i, run in enumerate(self.runs, 1):
            print(f"{i:>4}  {run.manifest}  {run.cell or '-'}  -> {run.run_dir}")


def plan_runs(manifests: Sequence[str | Path], overrides: Sequence[str] = (), out: Path | None = None,
              only: Sequence[str] = ()) -> RunPlan:
    """Validate every cell of every manifest and give each a run directory; ``only``: keep
    just the cells with these ids (as ``--dry-run`` prints them), in the manifests' order."""
    cells_by_manifest, failed, warnings = [], [], []
    for path in manifests:
        check = check_manifest(path, overrides)
        if check.errors:  # every manifest's problems, as validate reports them
            failed.append((str(path), check.problems))
        else:
            cells_by_manifest.append((Path(path), check.cells))
            warnings += check.warnings
    if failed:
        error = ManifestError([p for _, problems in failed for p in problems])
        error.path, error.by_file = failed[0][0], failed
        error.by_path = [(path, [p.text for p in problems if p.severity == "error"]) for path, problems in failed]
        raise error
    names = [cells[0].resolved.manifest.name for _, cells in cells_by_manifest]
    if len(set(names)) != len(names):
        raise ManifestError([f"two manifests are named {n!r}; give each its own name" for n in sorted(
            {n for n in names if names.count(n) > 1})])
    single = len(cells_by_manifest) == 1 and len(cells_by_manifest[0][1]) == 1 and not cells_by_manifest[0][1][0].id
    if out is not None:
        root = Path(out)
    else:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        top = names[0] if len(names) == 1 else "study"
        root = Path("runs") / top / stamp
    runs = []
    for path, cells in cells_by_manifest:
        for cell in cells:
            if single:
                run_dir = root
            elif len(cells_by_manifest) == 1:
                run_dir = root / cell.id
            else:
                run_dir = root / cell.resolved.manifest.name / (cell.id or "run")
            runs.append(PlannedRun(path, cell.id, cell.values, cell.resolved, run_dir))
    if only:
        unknown = sorted(set(only) - {run.cell for run in runs})
        if unknown:
            raise ManifestError([f"--only {c!r}: no such cell; the cells are: "
                                 + ", ".join(run.cell or "(no sweep)" for run in runs) for c in unknown])
        runs = [run for run in runs if run.cell in set(only)]
    return RunPlan(root, runs, single, warnings)


@dataclass
class Outcome:
    finished: list[Path]  # run directories with results
    failed: list[tuple[PlannedRun, str]]  # runs that raised, with their errors (the rest still ran)


def execute(plan: RunPlan, cache: Path | None, rerun: str | None = None) -> Outcome:
    """Run every planned run, one after another, in this process. ``rerun``: a stage that
    finished runs compute again, with the stages after it (``run_pipeline``'s ``rerun``)."""
    from rich.console import Console

    from powerkit.pipeline import run_pipeline

    console = Console(stderr=True)
    failed: list[tuple[PlannedRun, str]] = []
    finished: list[Path] = []
    start = time.perf_counter()
    for i, run in enumerate(plan.runs, 1):
        label = f"[{i}/{len(plan.runs)}] {run.resolved.manifest.name}" + (f" {run.cell}" if run.cell else "")
        if rerun is None and _finished(run):
            console.print(f"{label}: already finished in {run.run_dir}, skipped")
            finished.append(run.run_dir)
            continue
        if len(plan.runs) > 1:
            console.rule(label)
        try:
            finished.append(run_pipeline(run.resolved, out=run.run_dir, cache=cache, sweep=run.values,
                                         rerun=rerun))
        except PowerkitError as e:
            if plan.single:
                raise
            console.print(f"[red]{label} failed[/red]: {e}")
            failed.append((run, str(e)))
        except Exception as e:  # a bug in one cell must not lose the others' results
            if plan.single:
                raise
            console.print(f"[red]{label} crashed[/red]:\n{traceback.format_exc()}")
            failed.append((run, f"{type(e).__name__}: {e}"))
    if len(plan.runs) > 1:
        console.print(f"{len(plan.runs) - len(failed)}/{len(plan.runs)} runs finished in "
                      f"{time.perf_counter() - start:.0f} s under {plan.root}")
        for run, error in failed:
            console.print(f"[red]failed[/red] {run.run_dir}: {error}")
    return Outcome(finished, failed)


def _finished(run: PlannedRun) -> bool:
    manifest = run.run_dir / "manifest.yaml"
    return ((run.run_dir / "results.json").exists() and manifest.exists()
            and manifest.read_text() == run.resolved.to_yaml())
