"""`powerkit report`: the tables and plots of a study, from its runs' ``results.json``.

Everything is read from ``results.json`` files (nothing is recomputed), grouped by env,
sampler and data ratio. Runs of the same cell are pooled: their per-seed returns are
aggregated together with rliable. Sections:

- real-env return vs data ratio per sampler, IQM with 95% bootstrap CIs (the paper's Fig. 5);
- learning curves: real-env and in-model return during training;
- world-model train/validation L2 loss, mean and median over members, per ratio (Table 3);
- the exploitation gap: in-model return minus real-env return during training, a single
  model (``wm``) against the ensemble samplers (Fig. 3).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from powerkit.errors import PowerkitError
from powerkit.rundir import atomic_write_text

SINGLE_MODEL = "wm"


def find_results(dirs: Iterable[Path]) -> list[Path]:
    """Every ``results.json`` under ``dirs`` (the stage cache is not a run)."""
    found = []
    for d in dirs:
        d = Path(d)
        if d.is_file() and d.name == "results.json":
            found.append(d)
            continue
        if not d.is_dir():
            raise PowerkitError(f"report: {d} is not a directory of runs")
        found += [p for p in sorted(d.rglob("results.json")) if ".cache" not in p.parts]
    return found


def _gap(curve: dict) -> float | None:
    """Mean of in-model minus real-env return over the second half of training."""
    ins, real = curve.get("in_model_return") or [], curve.get("real_return") or []
    pairs = [(a, b) for a, b in zip(ins, real) if a is not None and b is not None
             and math.isfinite(a) and math.isfinite(b)]
    if not pairs:
        return None
    half = pairs[len(pairs) // 2:]
    return float(np.mean([a - b for a, b in half]))


def _run_entry(path: Path) -> dict[str, Any]:
    try:
        return _entry_of(path, json.loads(path.read_text()))
    except json.JSONDecodeError as e:
        raise PowerkitError(f"{path}: not valid JSON ({e})") from e
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise PowerkitError(f"{path}: not a powerkit results.json (no {e} where one is expected)") from e


def _entry_of(path: Path, r: dict[str, Any]) -> dict[str, Any]:
    # Sections a run's stages did not produce are absent (an offline agent has no world
    # models); only the evaluation is required.
    ev, wm, agent = r["eval"], r.get("world_models") or {}, r.get("agent") or {}
    seeds = ev.get("seed_return_means") or [ev["return_mean"]]
    return {
        "run_dir": str(path.parent),
        "name": r["name"],
        "env": r.get("env") or ev.get("env"),
        # A run without a sampler (bc, online PPO) is labelled by its agent.
        "sampler": agent.get("sampler") or agent.get("plugin") or "agent",
        "ratio": float((r.get("dataset") or {}).get("ratio", 100)),
        "transitions": (r.get("dataset") or {}).get("transitions"),
        "seed_return_means": [float(x) for x in seeds],
        "random_return_mean": ev["random_return_mean"],
        "train_loss": wm.get("train_loss", []),
        "val_loss": wm.get("val_loss", []),
        "curve": agent.get("curve", {}),
        "exploitation_gap": _gap(agent.get("curve", {})),
        "aggregate": ev.get("aggregate"),
    }


def build_report(dirs: Iterable[Path]) -> dict[str, Any]:
    """The report's numbers as a plain dict (what ``--format json`` prints)."""
    from powerkit.evaluate.aggregate import aggregate_seeds

    entries, skipped = [], []
    for path in find_results(dirs):
        try:
            entries.append(_run_entry(path))
        except PowerkitError as e:  # a foreign or damaged file must not hide the other runs
            skipped.append(str(e))
    cells: dict[tuple, list[dict]] = {}
    for e in entries:
        cells.setdefault((e["env"], e["sampler"], e["ratio"]), []).append(e)

    returns, warnings = [], []
    for (env, sampler, ratio), runs in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][2], kv[0][1])):
        seeds = [s for r in runs for s in r["seed_return_means"]]
        agg = runs[0]["aggregate"] if len(runs) == 1 and runs[0]["aggregate"] else aggregate_seeds(np.asarray(seeds))
        gaps = [r["exploitation_gap"] for r in runs if r["exploitation_gap"] is not None]
        names = sorted({r["name"] for r in runs})
        if len(names) > 1:  # pooled as seeds of one cell, though they came from different manifests
            warnings.append(f"{env} / {sampler} / {ratio:g}% pools runs of {len(names)} manifests "
                            f"({', '.join(names)}); report them from separate directories if they differ "
                            "in more than the seed")
        returns.append({
            "env": env, "sampler": sampler, "ratio": ratio, "transitions": runs[0]["transitions"],
            "manifests": names,
            "runs": [r["run_dir"] for r in runs], "seeds": len(seeds), "seed_return_means": seeds,
            "iqm": agg["iqm"], "mean": agg["mean"], "median": agg["median"],
            "random_return_mean": float(np.mean([r["random_return_mean"] for r in runs])),
            "exploitation_gap": float(np.mean(gaps)) if gaps else None,
        })

    world_models = []
    seen = set()
    for e in sorted(entries, key=lambda e: (e["env"], e["ratio"])):
        key = (e["env"], e["ratio"])
        if key in seen or not e["val_loss"]:  # samplers of one ratio share the (cached) ensemble
            continue
        seen.add(key)
        tl, vl = np.asarray(e["train_loss"], np.float64), np.asarray(e["val_loss"], np.float64)
        world_models.append({
            "env": e["env"], "ratio": e["ratio"], "transitions": e["transitions"], "members": len(tl),
            "train_loss_mean": float(tl.mean()), "train_loss_median": float(np.median(tl)),
            "val_loss_mean": float(vl.mean()), "val_loss_median": float(np.median(vl)),
        })

    curves = [{"env": e["env"], "sampler": e["sampler"], "ratio": e["ratio"], "run_dir": e["run_dir"],
               **{k: e["curve"].get(k) for k in ("env_steps", "in_model_return", "real_return")}}
              for e in entries]
    return {"runs": len(entries), "returns": returns, "world_models": world_models, "curves": curves,
            "skipped": skipped, "warnings": warnings}


# --- markdown and plots ---------------------------------------------------------------


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    return f"{x:.3g}" if abs(x) < 0.01 and x != 0 else f"{x:.1f}"


def _ci(m: dict) -> str:
    return f"{_fmt(m['point'])} [{_fmt(m['ci_low'])}, {_fmt(m['ci_high'])}]"


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _save(plt, fig, out: Path, name: str) -> str:
    fig.tight_layout()
    fig.savefig(out / name, dpi=100)
    plt.close(fig)
    return name


def _vs_ratio(plt, out: Path, rows: list[dict], value, title: str, ylabel: str, name: str,
              band=None, zero_line: bool = False) -> str:
    """One line per sampler of ``value(row)`` against the data ratio (log axis)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for sampler in sorted({r["sampler"] for r in rows}):
        pts = sorted((r for r in rows if r["sampler"] == sampler), key=lambda r: r["ratio"])
        x = [p["ratio"] for p in pts]
        ax.plot(x, [value(p) for p in pts], marker="o", label=sampler, lw=2.5 if sampler == SINGLE_MODEL else 1.5)
        if band is not None:
            low, high = zip(*(band(p) for p in pts))
            ax.fill_between(x, low, high, alpha=0.2)
    if zero_line:
        ax.axhline(0.0, color="grey", lw=0.8)
    if len({r["ratio"] for r in rows}) > 1:
        ax.set_xscale("log")
    ax.set_xlabel("% of dataset")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    return _save(plt, fig, out, name)


def _plots(report: dict, out: Path) -> dict[str, list[str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made: dict[str, list[str]] = {}
    envs = sorted({r["env"] for r in report["returns"]})
    for env in envs:
        rows = [r for r in report["returns"] if r["env"] == env]
        files = made.setdefault(env, [])
        ratios = sorted({r["ratio"] for r in rows})
        # Return vs data ratio per sampler (Figure 5), and the exploitation gap per sampler
        # (Figure 3's single model vs ensemble).
        if len(ratios) > 1:
            files.append(_vs_ratio(plt, out, rows, lambda r: r["iqm"]["point"], f"{env}",
                                   "real-env return (IQM, 95% CI)", f"return_vs_ratio_{_safe(env)}.png",
                                   band=lambda r: (r["iqm"]["ci_low"], r["iqm"]["ci_high"])))
        gaps = [r for r in rows if r["exploitation_gap"] is not None]
        if gaps:
            files.append(_vs_ratio(plt, out, gaps, lambda r: r["exploitation_gap"], f"{env}: exploitation gap",
                                   "in-model minus real-env return", f"exploitation_gap_{_safe(env)}.png",
                                   zero_line=True))
        # Learning curves, one panel per ratio: real (solid) and in-model (dashed) return.
        curves = [c for c in report["curves"] if c["env"] == env and c.get("env_steps")]
        if curves:
            fig, axes = plt.subplots(1, len(ratios), figsize=(4.5 * len(ratios), 3.6), squeeze=False)
            for ax, ratio in zip(axes[0], ratios):
                for i, c in enumerate(sorted((c for c in curves if c["ratio"] == ratio), key=lambda c: c["sampler"])):
                    color = f"C{i}"
                    if c.get("real_return"):
                        ax.plot(c["env_steps"], c["real_return"], color=color, label=f"{c['sampler']} real")
                    if c.get("in_model_return"):
                        ax.plot(c["env_steps"], c["in_model_return"], color=color, ls="--",
                                label=f"{c['sampler']} in-model")
                ax.set_title(f"{env}, {ratio:g}% of data")
                ax.set_xlabel("env steps (in the world models)")
                ax.set_ylabel("return")
            axes[0][0].legend(fontsize=7)
            files.append(_save(plt, fig, out, f"learning_curves_{_safe(env)}.png"))
    return made


def render_markdown(report: dict, plots: dict[str, list[str]]) -> str:
    lines = ["# powerkit report", "", f"{report['runs']} run(s). Returns are real-env returns of the trained agents "
             "(per seed: the mean over its evaluation episodes), aggregated over seeds with rliable: "
             "IQM, mean and median with 95% stratified-bootstrap confidence intervals.", ""]
    notes = [f"Skipped: {reason}" for reason in report.get("skipped", [])]
    notes += [f"Warning: {warning}" for warning in report.get("warnings", [])]
    lines += [f"- {note}" for note in notes] + ([""] if notes else [])
    lines += ["## Real-env return", "",
              "| env | sampler | % data | transitions | seeds | IQM [95% CI] | mean [95% CI] | median | random |",
              "|---|---|---:|---:|---:|---|---|---:|---:|"]
    for r in report["returns"]:
        lines.append(f"| {r['env']} | {r['sampler']} | {r['ratio']:g} | {r['transitions']} | {r['seeds']} | "
                     f"{_ci(r['iqm'])} | {_ci(r['mean'])} | {_fmt(r['median']['point'])} | "
                     f"{_fmt(r['random_return_mean'])} |")
    for env, files in plots.items():
        for f in files:
            lines += ["", f"![{f}]({f})"]
    lines += ["", "## World models (L2 loss over members)", "",
              "| env | % data | transitions | members | train mean | train median | val mean | val median |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for w in report["world_models"]:
        lines.append(f"| {w['env']} | {w['ratio']:g} | {w['transitions']} | {w['members']} | "
                     f"{w['train_loss_mean']:.3g} | {w['train_loss_median']:.3g} | "
                     f"{w['val_loss_mean']:.3g} | {w['val_loss_median']:.3g} |")
    lines += ["", "## Exploitation gap", "",
              "In-model return (training episodes) minus real-env return (evaluation episodes after each "
              "chunk), averaged over the second half of training. A single world model (`wm`) is "
              "exploitable where an ensemble is not: its gap should be the larger.", "",
              "| env | % data | sampler | gap | IQM real return |", "|---|---:|---|---:|---:|"]
    for r in sorted(report["returns"], key=lambda r: (r["env"], r["ratio"], r["sampler"] != SINGLE_MODEL, r["sampler"])):
        lines.append(f"| {r['env']} | {r['ratio']:g} | {r['sampler']} | {_fmt(r['exploitation_gap'])} | "
                     f"{_fmt(r['iqm']['point'])} |")
    return "\n".join(lines) + "\n"


def checked_report(dirs: Iterable[Path]) -> dict[str, Any]:
    """``build_report``, refusing an empty one; files it skipped are warned about on stderr."""
    import sys

    dirs = list(dirs)
    report = build_report(dirs)
    for reason in report["skipped"]:
        print(f"warning: skipped {reason}", file=sys.stderr)
    for warning in report["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    if not report["runs"]:
        raise PowerkitError(f"report: no results.json of a finished run under {', '.join(map(str, dirs))} "
                            "(has a run finished?)")
    return report


def write_report(dirs: Iterable[Path], out: Path) -> Path:
    """Write ``report.md``, ``report.json`` and the PNG plots into ``out``; returns report.md."""
    report = checked_report(dirs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plots = _plots(report, out)
    report["plots"] = plots
    atomic_write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
    path = out / "report.md"
    atomic_write_text(path, render_markdown(report, plots))
    return path
