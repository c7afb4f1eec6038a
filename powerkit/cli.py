"""The ``powerkit`` command: run · validate · plugins · schema.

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


def _print_problems(path: str, problems: Sequence[str]) -> None:
    print(f"{path}: {len(problems)} problem(s)", file=sys.stderr)
    for problem in problems:
        print(problem, file=sys.stderr)


def _cmd_run(args: argparse.Namespace) -> int:
    from powerkit.manifest import ManifestError, load_manifest

    try:
        resolved = load_manifest(args.manifest, args.overrides)
    except ManifestError as e:
        _print_problems(args.manifest, e.problems)
        return 2
    try:
        from powerkit.pipeline import run_pipeline
    except ModuleNotFoundError as e:
        if e.name != "powerkit.pipeline":
            raise
        print("error: this powerkit has no pipeline (no module powerkit.pipeline)", file=sys.stderr)
        return 1
    run_dir = run_pipeline(resolved, out=Path(args.out) if args.out else None,
                           cache=None if args.no_cache else Path(args.cache))
    print(run_dir)
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from powerkit.manifest import ManifestError, load_manifest

    status = 0
    for path in args.manifests:
        try:
            load_manifest(path, args.overrides or ())
        except ManifestError as e:
            _print_problems(path, e.problems)
            status = 2
        else:
            print(f"{path}: ok")
    return status


def _cmd_plugins(args: argparse.Namespace) -> int:
    from powerkit.registry import get_registry

    registry = get_registry()
    rows = [
        {
            "kind": c.kind, "name": c.name, "distribution": c.distribution,
            "version": c.version, "description": c.description,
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
        from rich.table import Table

        columns = ("kind", "name", "distribution", "version", "description")
        table = Table(*columns)
        for row in rows:
            table.add_row(*(row[k] for k in columns))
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

    run = sub.add_parser("run", help="run a manifest's pipeline", description="Run a manifest.")
    run.add_argument("manifest", metavar="MANIFEST")
    run.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="overrides, e.g. agent.params.lr=1e-3"
    )
    run.add_argument("--out", metavar="DIR", help="the run directory (default: runs/<name>/<run id>/)")
    run.add_argument("--cache", metavar="DIR", default="runs/.cache",
                     help="stage cache: datasets and ensembles reused across runs with identical inputs "
                          "(default: runs/.cache)")
    run.add_argument("--no-cache", action="store_true", help="recompute every stage")
    run.set_defaults(func=_cmd_run)

    validate = sub.add_parser(
        "validate", help="check manifests without running anything",
        description="Check manifests against the registered plugins. Exit 0 if all are "
        "valid, 2 if any is not.",
    )
    validate.add_argument("manifests", nargs="+", metavar="MANIFEST")
    validate.add_argument(
        "--set", dest="overrides", action="append", metavar="KEY=VALUE",
        help="an override applied to every manifest (repeatable)",
    )
    validate.set_defaults(func=_cmd_validate)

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
    if extra and args.command == "run" and not any(a.startswith("-") for a in extra):
        args.overrides = [*args.overrides, *extra]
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
