"""The ``powerkit`` command: run · validate · report · plugins · schema.

Only ``run`` imports the pipeline (and so JAX); the other commands must stay cheap, which
is why heavy imports here are made inside the command functions.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from powerkit.errors import PowerkitError


def _print_problems(path: str, problems: Sequence) -> None:
    """A header, then one ``file:line:column: path: message`` line per Problem (stderr)."""
    print(f"{path}: {len(problems)} problem(s)", file=sys.stderr)
    for problem in problems:
        print(problem.format_text(), file=sys.stderr)


def _split_targets(targets: Sequence[str]) -> tuple[list[str], list[str]]:
    """``run``'s positionals: manifests, and ``KEY=VALUE`` overrides applied to each.

    An existing file is a manifest even with ``=`` in its path (a sweep cell's saved
    ``runs/study/sampler=dr,ratio=5/manifest.yaml``); a KEY never holds a ``/``."""

    def is_manifest(t: str) -> bool:
        return "=" not in t or Path(t).is_file() or "/" in t.split("=", 1)[0]

    manifests = [t for t in targets if is_manifest(t)]
    overrides = [t for t in targets if not is_manifest(t)]
    return manifests, overrides


def _cmd_run(args: argparse.Namespace) -> int:
    from powerkit.manifest import ManifestError
    from powerkit.sweep import plan_runs

    manifests, overrides = _split_targets(args.targets)
    if not manifests:
        print("error: give at least one MANIFEST", file=sys.stderr)
        return 2
    try:
        plan = plan_runs(manifests, overrides, out=Path(args.out) if args.out else None, only=args.only or ())
    except ManifestError as e:
        by_file = getattr(e, "by_file", None) or [(getattr(e, "path", " ".join(manifests)), e.records)]
        for path, problems in by_file:
            _print_problems(path, problems)
        return 2
    for warning in plan.warnings:
        print(warning.format_text(), file=sys.stderr)
    if args.dry_run:
        plan.print()
        return 0
    try:
        from powerkit.sweep import execute
    except ModuleNotFoundError as e:
        if e.name not in ("powerkit.pipeline", "jax"):
            raise
        print(f"error: cannot run pipelines here (no module {e.name})", file=sys.stderr)
        return 1
    outcome = execute(plan, cache=None if args.no_cache else Path(args.cache), rerun=args.rerun)
    if args.report and outcome.finished:
        from powerkit.report import write_report

        root = outcome.finished[0] if plan.single else plan.root
        print(write_report(outcome.finished, root))
    print(outcome.finished[0] if plan.single else plan.root)
    return 1 if outcome.failed else 0


def _cmd_report(args: argparse.Namespace) -> int:
    from powerkit.report import checked_report, write_report

    dirs = [Path(d) for d in args.dirs]
    if args.format == "json":
        report = checked_report(dirs)
        text = json.dumps(report, indent=2)
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "report.json").write_text(text + "\n")
        print(text)
        return 0
    print(write_report(dirs, Path(args.out) if args.out else dirs[0]))
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from powerkit.manifest import check_manifest

    # KEY=VALUE positionals are overrides, as for `run`, so a run's command line validates as written.
    manifests, positional = _split_targets(args.targets)
    if not manifests:
        print("error: give at least one MANIFEST", file=sys.stderr)
        return 2
    overrides = [*positional, *(args.overrides or ())]
    checks = [check_manifest(path, overrides) for path in manifests]

    def failed(check) -> bool:
        return bool(check.errors or (args.strict and check.warnings))

    status = 2 if any(failed(c) for c in checks) else 0
    if args.format == "json":
        print(json.dumps({
            "version": 1,
            "ok": status == 0,
            "strict": args.strict,
            "manifests": [{"file": c.file, "ok": not failed(c), "cells": c.n_cells,
                           "errors": len(c.errors), "warnings": len(c.warnings)} for c in checks],
            "problems": [p.to_dict() for c in checks for p in c.problems],
        }, indent=2))
    elif args.format == "github":
        for check in checks:
            for problem in check.problems:
                print(replace(problem, file=_repo_relative(problem.file)).format_github())
        errors, warnings = (sum(len(getattr(c, k)) for c in checks) for k in ("errors", "warnings"))
        print(f"powerkit validate: {len(checks)} manifest(s), {errors} error(s), {warnings} warning(s)"
              + (" (--strict: warnings fail)" if args.strict and warnings else ""))
    else:
        for path, check in zip(manifests, checks):
            if failed(check):
                _print_problems(path, check.problems)
                continue
            print(f"{path}: ok" + (f" ({check.n_cells} sweep cells)" if check.n_cells > 1 else ""))
            for warning in check.warnings:
                print(warning.format_text())
    return status


def _repo_relative(file: str | None) -> str | None:
    """GitHub places an annotation by a path relative to the checkout (the working directory)."""
    if file is None or not os.path.isabs(file):
        return file
    try:
        relative = os.path.relpath(file)
    except ValueError:  # another drive (Windows)
        return file
    return file if relative.startswith("..") else relative


def _cmd_plugins(args: argparse.Namespace) -> int:
    from powerkit.registry import get_registry

    registry = get_registry()
    rows = [
        {
            "kind": c.kind, "name": c.name, "distribution": c.distribution,
            "version": c.version, "description": c.description,
            **({"requires": sorted(c.requires)} if c.kind == "agent" else {}),
        }
        for c in registry.components()
    ]
    if args.json:
        broken = [
            {
                "entry_point": b.entry_point, "distribution": b.distribution,
                "version": b.version, "error": b.error, "message": b.message,
            }
            for b in registry.broken
        ]
        print(json.dumps({"components": rows, "broken": broken}, indent=2))
    else:
        from rich.console import Console
        from rich.table import Column, Table

        columns = ("kind", "name", "distribution", "version", "description")
        # Names are copied into manifests: never cut them; the description wraps instead.
        table = Table(*(Column(c, no_wrap=c != "description", min_width=len(c)) for c in columns))
        for row in rows:
            # What an agent needs decides which manifest sections it reads: show it.
            needs = f" (requires: {', '.join(row['requires'])})" if "requires" in row else ""
            table.add_row(*(row[k] + (needs if k == "description" else "") for k in columns))
        Console().print(table)
    # Warnings go to stderr in both modes, so `--json | jq` still parses and a user
    # looking at a terminal still sees them.
    for b in registry.broken:
        print(f"warning: {b.message}", file=sys.stderr)
    return 0


def _cmd_schema(args: argparse.Namespace) -> int:
    from powerkit.manifest import manifest_json_schema
    from powerkit.registry import get_registry

    print(json.dumps(manifest_json_schema(get_registry()), indent=2))
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="powerkit", description="Offline model-based RL by POWER, driven by YAML manifests."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run", help="run manifests (and their sweeps)",
        description="Run one or more manifests. A manifest with a `sweep:` section runs every cell "
        "of its grid, one run directory each; stages with identical inputs are reused from the cache.",
    )
    run.add_argument("targets", nargs="+", metavar="MANIFEST|KEY=VALUE",
                     help="manifests, and overrides applied to each, e.g. agent.params.lr=1e-3")
    run.add_argument("--out", metavar="DIR", help="the run directory; for several runs the folder that "
                     "holds them (default: runs/<name>/<run id>/)")
    run.add_argument("--dry-run", action="store_true", help="print the runs (cells) and their directories; run nothing")
    run.add_argument("--only", metavar="CELL", action="append",
                     help="run only this cell of the sweep (its id as --dry-run prints it, e.g. "
                          "'sampler=dr,ratio=5'); repeat for several")
    run.add_argument("--report", action="store_true", help="write report.md (powerkit report) when done")
    run.add_argument("--cache", metavar="DIR", default="runs/.cache",
                     help="stage cache: datasets and ensembles reused across runs with identical inputs "
                          "(default: runs/.cache)")
    run.add_argument("--no-cache", action="store_true", help="recompute every stage")
    run.add_argument("--rerun", metavar="STAGE",
                     help="compute this stage of finished or resumed runs again, and every stage after it "
                          "(dataset, world_models, agent or evaluate), e.g. `--rerun evaluate` after an "
                          "upgrade; the earlier results.json is kept as results.previous.json")
    run.set_defaults(func=_cmd_run)

    validate = sub.add_parser(
        "validate", help="check manifests without running anything",
        description="Check manifests (every sweep cell) against the registered plugins, without "
        "importing JAX. Each problem names FILE:LINE:COLUMN of its YAML node, or the override "
        "that set it. Exit 0 if all are valid, 2 if any is not (warnings count with --strict).",
    )
    validate.add_argument("targets", nargs="+", metavar="MANIFEST|KEY=VALUE",
                          help="manifests, and overrides applied to each, as `run` takes them")
    validate.add_argument(
        "--set", dest="overrides", action="append", metavar="KEY=VALUE",
        help="an override applied to every manifest (repeatable; the same as a KEY=VALUE positional)",
    )
    validate.add_argument(
        "--format", choices=("text", "json", "github"), default="text",
        help="text: FILE:LINE:COLUMN: PATH: MESSAGE lines (default); json: one document on stdout "
        "(docs/manifest.md); github: GitHub Actions annotations (::error file=...,line=...,col=...::...)",
    )
    validate.add_argument("--strict", action="store_true",
                          help="warnings (e.g. a section the agent ignores) also exit 2")
    validate.set_defaults(func=_cmd_validate)

    report = sub.add_parser(
        "report", help="tables and plots from finished runs",
        description="Collect every results.json under DIR... and write report.md with PNG plots "
        "(return vs data ratio per sampler with 95% CIs, learning curves, world-model losses per ratio, "
        "the exploitation gap), or the same numbers as JSON.",
    )
    report.add_argument("dirs", nargs="+", metavar="DIR")
    report.add_argument("--out", metavar="DIR", help="where report.md and the plots go (default: the first DIR)")
    report.add_argument("--format", choices=("md", "json"), default="md",
                        help="md: report.md and PNGs; json: the numbers on stdout (and report.json with --out)")
    report.set_defaults(func=_cmd_report)

    plugins = sub.add_parser("plugins", help="list registered components")
    plugins.add_argument("--json", action="store_true", help="print JSON instead of a table")
    plugins.set_defaults(func=_cmd_plugins)

    schema = sub.add_parser("schema", help="print the manifest JSON Schema (for editors)")
    schema.set_defaults(func=_cmd_schema)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``powerkit`` console script; returns the exit status."""
    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    # argparse stops filling a nargs="*" positional at the first option, so overrides
    # written after `--out DIR` arrive here; they are still overrides.
    if extra and args.command in ("run", "validate") and not any(a.startswith("-") for a in extra):
        args.targets = [*args.targets, *extra]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return args.func(args)
    except PowerkitError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # `powerkit plugins --json | head`: the reader left; don't print a traceback.
        sys.stdout = open(os.devnull, "w")
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
