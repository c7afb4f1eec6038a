"""`powerkit report`: the tables and plots of a study, from its runs' ``results.json``.

Everything is read from ``results.json`` files (nothing is recomputed), grouped by env,
sampler, data ratio and any other sweep value (``results.json``'s ``sweep``), so cells of
an ``agent.params.lr`` sweep are rows of their own, not seeds of one. Runs of one row are
pooled: their per-seed returns are aggregated together with rliable. Runs of a row with
different top-level seeds are draws (own dataset, ensemble and agents): each draw is
also aggregated on its own. Sections:

- real-env return vs data ratio per sampler, IQM with 95% bootstrap CIs (the paper's Fig. 5),
  greedy; the mean return with sampled actions beside it; each draw where there are several;
- learning curves: real-env and in-model return during training;
- world-model train/validation MSE (and ½·MSE), mean and median over members, steps trained and
  why training stopped, per ratio (Table 3);
- the exploitation gap: in-model return minus real-env return during training, a single
  model (``wm``) against the ensemble samplers (Fig. 3);
- imagined whole episodes: each run's agent, zero-action and random policies' returns in each
  member beside their real returns (``eval.imagined``), and how many members rank the
  references as the real env does;
- against the references: an agent trained online in the real env (``ppo_online``: no
  dataset, no ratio) is a row of its own and a horizontal line in the return-vs-ratio plot,
  and every POWER row's IQM is scored against it and against the curated data's behaviour
  checkpoints (median and best), each measured from the random policy's return.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from powerkit.errors import PowerkitError
from powerkit.rundir import atomic_write_text

SINGLE_MODEL = "wm"
REFERENCE = "real_env"  # trained_in (powerkit.stages.trained_in) of an online baseline


def _pct(ratio: float | None) -> str:
    return "–" if ratio is None else f"{ratio:g}"


def _ratio_order(ratio: float | None) -> tuple[bool, float]:
    return (ratio is None, ratio or 0.0)  # references after the ratios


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


# Sweep keys the report's own columns already show (sampler, % data) or that tell draws
# apart (the top-level seed): every other sweep value makes a row of its own.
_SHOWN_KEYS = ("sampler.plugin", "dataset.params.ratio", "seed")


def _entry_of(path: Path, r: dict[str, Any]) -> dict[str, Any]:
    # Sections a run's stages did not produce are absent (an offline agent has no world
    # models); only the evaluation is required. Fields later versions added (sweep, sampled
    # returns) are optional, so older runs still report.
    ev, wm, agent = r["eval"], r.get("world_models") or {}, r.get("agent") or {}
    dataset = r.get("dataset") or {}
    # Older results.json have no trained_in: an agent without a dataset learned online.
    trained_in = agent.get("trained_in") or ("world_models" if wm else "dataset" if dataset else "real_env")
    seeds = ev.get("seed_return_means") or [ev["return_mean"]]
    sampled = ev.get("seed_return_means_sampled")
    sweep = dict(r.get("sweep") or {})
    from powerkit.pictures import visual_pictures_of

    return {
        "run_dir": str(path.parent),
        "pictures": [str(path.parent / p) for p in visual_pictures_of(r) if (path.parent / p).exists()],
        "name": r["name"],
        "seed": int(r.get("seed", 0)),
        "first_seed": int(agent.get("first_seed", 0)),  # newer results.json (evaluate.first_seed)
        "settings": _run_settings(path.parent),
        "sweep": {k: v for k, v in sweep.items() if k not in _SHOWN_KEYS},
        "env": r.get("env") or ev.get("env"),
        # A run without a sampler (bc, online PPO) is labelled by its agent.
        "sampler": agent.get("sampler") or agent.get("plugin") or "agent",
        "trained_in": trained_in,
        # An online agent saw no dataset: it has no ratio (a reference line across all ratios).
        "ratio": None if trained_in == REFERENCE else float(dataset.get("ratio", 100)),
        "transitions": dataset.get("transitions"),
        "behavior_returns": [float(x) for x in dataset.get("behavior_returns") or []],
        "seed_return_means": [float(x) for x in seeds],
        "seed_return_means_sampled": None if sampled is None else [float(x) for x in sampled],
        "random_return_mean": ev["random_return_mean"],
        # Per-member MSE on each split (train_loss / val_loss in older results.json).
        "train_loss": wm.get("train_mse", wm.get("train_loss", [])),
        "val_loss": wm.get("val_mse", wm.get("val_loss", [])),
        "val_half_mse": wm.get("val_half_mse"),  # the paper prototype's ½·MSE (newer results.json)
        "test_loss": wm.get("test_mse"),  # rows the subsample left out (newer results.json, below 100%)
        # Multi-step error (newer results.json): on validation episodes, or below 100% (a subsample
        # of single rows has none) on the episodes of the rows it left out.
        "open_loop": wm.get("val_open_loop_error") or wm.get("test_open_loop_error"),
        "wm_steps": wm.get("steps"), "wm_stop_reason": wm.get("stop_reason"), "wm_diverged": wm.get("diverged"),
        "curve": agent.get("curve", {}),
        "exploitation_gap": _gap(agent.get("curve", {})),
        "aggregate": ev.get("aggregate"),
        "imagined": ev.get("imagined"),  # newer results.json, runs with world models
    }


def _run_settings(run_dir: Path) -> dict[str, Any] | None:
    """The run's manifest.yaml flattened to ``{dotted key: value}``, less what tells the draws
    and the seeds of one setting apart (``seed``, ``evaluate.first_seed``) and the name (the
    report warns about names on its own); None where the run directory has no readable one."""
    import yaml

    try:
        data = yaml.safe_load((run_dir / "manifest.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return None
    if not isinstance(data, dict):
        return None
    flat: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict) and value:
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            flat[prefix] = value

    walk("", data)
    for key in ("name", "seed", "evaluate.first_seed"):
        flat.pop(key, None)
    return flat


def _agent_ids(run: dict) -> set:
    """Which agents of its draw a run trained: seed indices ``first_seed …``; a lone seed at
    0 trained with the agent stage's own key, an agent of its own (``seed_keys``)."""
    n, first = len(run["seed_return_means"]), run["first_seed"]
    return {"stage key"} if n == 1 and first == 0 else set(range(first, first + n))


def _pooling_warnings(label: str, runs: list[dict]) -> list[str]:
    """What makes a cell's pooled seeds not independent draws of one setting: runs whose
    manifests differ in more than the seed, or that trained the same agents twice."""
    out = []
    settings = [r["settings"] for r in runs if r["settings"] is not None]
    keys = sorted({k for s in settings for k in s})
    differ = [k for k in keys if len({json.dumps(s.get(k), sort_keys=True, default=str) for s in settings}) > 1]
    if differ:
        shown = ", ".join(differ[:5]) + (f" and {len(differ) - 5} more" if len(differ) > 5 else "")
        out.append(f"{label} pools runs whose manifests differ in more than the seed ({shown}); "
                   "report them from separate directories, or sweep the setting")
    for i, a in enumerate(runs):
        for b in runs[i + 1:]:
            if a["seed"] == b["seed"] and a["settings"] == b["settings"] and _agent_ids(a) & _agent_ids(b):
                out.append(f"{label}: {a['run_dir']} and {b['run_dir']} trained the same agents "
                           f"(seed {a['seed']}, agent seeds {sorted(map(str, _agent_ids(a) & _agent_ids(b)))}), "
                           "pooled twice; a run that adds seeds to a study sets evaluate.first_seed")
    return out


OPEN_LOOP_REPORTED = 10  # the horizon of the world-model table's open-loop column


def _open_loop_at(open_loop: dict | None, horizon: int) -> float | None:
    """The members' median open-loop error at ``horizon`` steps, if it was measured there."""
    if not open_loop or horizon not in open_loop.get("horizons", []):
        return None
    return float(open_loop["median"][open_loop["horizons"].index(horizon)])


def _values_key(values: dict[str, Any]) -> str:
    """A hashable, ordered key of sweep values (which may be lists or mappings)."""
    return json.dumps(values, sort_keys=True, default=str)


def _aggregate(runs: list[dict], aggregate_seeds) -> dict:
    """rliable over every seed of ``runs``; one run's own aggregate where it is the only one."""
    if len(runs) == 1 and runs[0]["aggregate"]:
        return runs[0]["aggregate"]
    return aggregate_seeds(np.asarray([s for r in runs for s in r["seed_return_means"]]))


def build_report(dirs: Iterable[Path]) -> dict[str, Any]:
    """The report's numbers as a plain dict (what ``--format json`` prints)."""
    from powerkit.evaluate.aggregate import aggregate_seeds

    entries, skipped = [], []
    for path in find_results(dirs):
        try:
            entries.append(_run_entry(path))
        except PowerkitError as e:  # a foreign or damaged file must not hide the other runs
            skipped.append(str(e))
    # A row: one env, sampler, ratio and set of other sweep values; its runs' top-level seeds
    # are draws (own dataset, ensemble and agents), pooled in the row and also shown apart.
    cells: dict[tuple, list[dict]] = {}
    for e in entries:
        cells.setdefault((e["env"], e["sampler"], e["ratio"], _values_key(e["sweep"])), []).append(e)

    returns, warnings = [], []
    for (env, sampler, ratio, values), runs in sorted(cells.items(), key=lambda kv: (
            kv[0][0], _ratio_order(kv[0][2]), kv[0][1], kv[0][3] != "{}", kv[0][3])):
        seeds = [s for r in runs for s in r["seed_return_means"]]
        agg = _aggregate(runs, aggregate_seeds)
        by_draw: dict[int, list[dict]] = {}
        for r in runs:
            by_draw.setdefault(r["seed"], []).append(r)
        draws = []
        for seed, draw_runs in sorted(by_draw.items()):
            draw_agg = agg if len(by_draw) == 1 else _aggregate(draw_runs, aggregate_seeds)
            draw_seeds = [s for r in draw_runs for s in r["seed_return_means"]]
            draws.append({"seed": seed, "runs": [r["run_dir"] for r in draw_runs], "seeds": len(draw_seeds),
                          "seed_return_means": draw_seeds, "iqm": draw_agg["iqm"], "mean": draw_agg["mean"],
                          "median": draw_agg["median"]})
        # Sampled-action returns only where every run has them (older runs do not).
        sampled = None if any(r["seed_return_means_sampled"] is None for r in runs) else \
            [s for r in runs for s in r["seed_return_means_sampled"]]
        gaps = [r["exploitation_gap"] for r in runs if r["exploitation_gap"] is not None]
        names = sorted({r["name"] for r in runs})
        label = f"{env} / {sampler} / {_pct(ratio)}%" + "".join(f" / {k}={v}" for k, v in runs[0]["sweep"].items())
        if len(names) > 1:  # pooled as seeds of one cell, though they came from different manifests
            warnings.append(f"{label} pools runs of {len(names)} manifests "
                            f"({', '.join(names)}); report them from separate directories if they differ "
                            "in more than the seed")
        warnings += _pooling_warnings(label, runs)
        returns.append({
            "env": env, "sampler": sampler, "ratio": ratio, "sweep": runs[0]["sweep"],
            "reference": runs[0]["trained_in"] == REFERENCE,
            "transitions": runs[0]["transitions"], "manifests": names,
            "runs": [r["run_dir"] for r in runs], "seeds": len(seeds), "seed_return_means": seeds,
            "iqm": agg["iqm"], "mean": agg["mean"], "median": agg["median"], "draws": draws,
            "seed_return_means_sampled": sampled,
            "return_mean_sampled": None if not sampled else float(np.mean(sampled)),
            "random_return_mean": float(np.mean([r["random_return_mean"] for r in runs])),
            "exploitation_gap": float(np.mean(gaps)) if gaps else None,
        })

    world_models = []
    seen = set()
    for e in sorted(entries, key=lambda e: (e["env"], _ratio_order(e["ratio"]), e["seed"], _values_key(e["sweep"]))):
        # Samplers (and agent settings) of one ratio share the (cached) ensemble; a draw or a
        # swept world-model or dataset setting makes another.
        made_by = {k: v for k, v in e["sweep"].items() if k.split(".")[0] in ("world_model", "dataset")}
        key = (e["env"], e["ratio"], e["seed"], _values_key(made_by))
        if key in seen or not e["val_loss"]:
            continue
        seen.add(key)
        tl, vl = np.asarray(e["train_loss"], np.float64), np.asarray(e["val_loss"], np.float64)
        world_models.append({
            "env": e["env"], "ratio": e["ratio"], "seed": e["seed"], "sweep": made_by,
            "transitions": e["transitions"], "members": len(tl),
            "train_loss_mean": float(tl.mean()), "train_loss_median": float(np.median(tl)),
            "val_loss_mean": float(vl.mean()), "val_loss_median": float(np.median(vl)),
            "val_half_mse_mean": None if e["val_half_mse"] is None else float(np.mean(e["val_half_mse"])),
            "test_loss_mean": None if e["test_loss"] is None else float(np.mean(e["test_loss"])),
            "test_loss_median": None if e["test_loss"] is None else float(np.median(e["test_loss"])),
            "steps_median": None if e["wm_steps"] is None else float(np.median(e["wm_steps"])),
            "stop_reasons": None if e["wm_stop_reason"] is None else
            {r: e["wm_stop_reason"].count(r) for r in dict.fromkeys(e["wm_stop_reason"])},
            "diverged": None if e["wm_diverged"] is None else int(sum(e["wm_diverged"])),
            "open_loop_10": _open_loop_at(e["open_loop"], OPEN_LOOP_REPORTED),
        })

    curves = [{"env": e["env"], "sampler": e["sampler"], "ratio": e["ratio"], "sweep": e["sweep"], "seed": e["seed"],
               "run_dir": e["run_dir"], **{k: e["curve"].get(k) for k in ("env_steps", "in_model_return", "real_return")}}
              for e in entries]
    behavior = _behavior(entries)
    return {"runs": len(entries), "returns": returns, "world_models": world_models, "curves": curves,
            "behavior": behavior, "against_references": _against_references(returns, behavior),
            "skipped": skipped, "warnings": warnings,
            "pictures": [{"name": e["name"], "env": e["env"], "sampler": e["sampler"], "sweep": e["sweep"],
                          "files": e["pictures"]} for e in entries if e["pictures"]],
            "imagined": [_imagined_rows(e) for e in entries if e.get("imagined")]}


def _imagined_rows(e: dict) -> dict[str, Any]:
    """One run's ``eval.imagined``: per policy, its imagined return in each member beside its real one."""
    im = e["imagined"]
    real = im.get("real") or {}
    agent = np.asarray(im["agent"], np.float64)  # [seeds, members]
    policies = [("agent", agent.mean(0).tolist(),
                 None if real.get("agent") is None else float(np.mean(real["agent"])))]
    if "agent_forward_velocity" in im:  # Brax's locomotion envs: what the members make of its gait
        real_velocity = real.get("agent_forward_velocity")
        policies.append(("agent, forward m/s", np.mean(im["agent_forward_velocity"], 0).tolist(),
                         None if real_velocity is None else float(np.mean(real_velocity))))
    policies += [(name, im[name], real.get(name)) for name in ("zero_action", "random") if name in im]
    return {"name": e["name"], "env": e["env"], "sampler": e["sampler"], "sweep": e["sweep"],
            "run_dir": e["run_dir"], "episodes": im.get("episodes"),
            "policies": [{"policy": p, "imagined_per_member": m, "real": r} for p, m, r in policies],
            "orders_zero_action_and_random_as_real": im.get("orders_zero_action_and_random_as_real")}


def _behavior(entries: list[dict]) -> dict[str, dict]:
    """Per env, the curated data's behaviour-checkpoint returns (of its first draw: each draw
    curates its own): median and best, the yardsticks an online baseline and POWER meet."""
    out: dict[str, dict] = {}
    for e in sorted(entries, key=lambda e: e["seed"]):
        if e["behavior_returns"] and e["env"] not in out:
            b = np.asarray(e["behavior_returns"], np.float64)
            out[e["env"]] = {"seed": e["seed"], "returns": b.tolist(), "median": float(np.median(b)),
                             "best": float(b.max())}
    return out


def _score(x: float, random: float, against: float) -> float | None:
    """``x`` as a fraction of ``against``, both measured from the random policy's return."""
    return None if against == random else float((x - random) / (against - random))


def _against_references(returns: list[dict], behavior: dict[str, dict]) -> list[dict]:
    """Every row's IQM scored against its env's online baseline(s) and behaviour checkpoints
    (an online baseline's own row against the behaviour checkpoints only)."""
    out = []
    for r in returns:
        refs = [x for x in returns if x["reference"] and x["env"] == r["env"] and x is not r]
        if not refs and r["env"] not in behavior:
            continue
        iqm, random = r["iqm"]["point"], r["random_return_mean"]
        b = behavior.get(r["env"])
        out.append({"env": r["env"], "sampler": r["sampler"], "ratio": r["ratio"], "sweep": r["sweep"], "iqm": iqm,
                    "vs_online": {x["sampler"]: _score(iqm, random, x["iqm"]["point"]) for x in refs},
                    "vs_median_behavior": None if b is None else _score(iqm, random, b["median"]),
                    "vs_best_behavior": None if b is None else _score(iqm, random, b["best"])})
    return out


# --- markdown and plots ---------------------------------------------------------------


def _fmt3(x: float | int | None, spec: str = ".3g") -> str:
    return "–" if x is None else format(x, spec)


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    return f"{x:.3g}" if abs(x) < 0.01 and x != 0 else f"{x:.1f}"


def _ci(m: dict) -> str:
    return f"{_fmt(m['point'])} [{_fmt(m['ci_low'])}, {_fmt(m['ci_high'])}]"


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _sweep_text(report: dict):
    """``fn(values) -> "lr=0.001, members=5"``: sweep values by the short names cell ids use."""
    from powerkit.manifest import _short_names

    keys = list(dict.fromkeys(k for section in ("returns", "world_models", "curves")
                              for row in report.get(section, []) for k in row.get("sweep") or {}))
    names = _short_names(keys)

    def text(values: dict | None) -> str:
        return ", ".join(f"{names.get(k, k)}={v if isinstance(v, str) else json.dumps(v)}"
                         for k, v in (values or {}).items())

    return text


def _series(row: dict, sweep_text) -> str:
    """A plot line's label: the sampler, and the sweep values that set its row apart."""
    values = sweep_text(row.get("sweep"))
    return f"{row['sampler']} ({values})" if values else row["sampler"]


def _save(plt, fig, out: Path, name: str) -> str:
    fig.tight_layout()
    fig.savefig(out / name, dpi=100)
    plt.close(fig)
    return name


def _vs_ratio(plt, out: Path, rows: list[dict], value, title: str, ylabel: str, name: str, label,
              band=None, zero_line: bool = False, references: list[dict] = ()) -> str:
    """One line per sampler (and other sweep values) of ``value(row)`` against the data ratio
    (log axis); ``references`` (rows without a ratio) are horizontal lines across it."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, ref in enumerate(references):
        color = "black" if i == 0 else f"C{9 - i}"
        ax.axhline(value(ref), color=color, ls=":", lw=1.5, label=f"{label(ref)} (real env)")
        if band is not None:
            ax.axhspan(*band(ref), color=color, alpha=0.08)
    for series in sorted({label(r) for r in rows}):
        pts = sorted((r for r in rows if label(r) == series), key=lambda r: r["ratio"])
        x = [p["ratio"] for p in pts]
        ax.plot(x, [value(p) for p in pts], marker="o", label=series,
                lw=2.5 if pts[0]["sampler"] == SINGLE_MODEL else 1.5)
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

    sweep_text = _sweep_text(report)

    def label(row: dict) -> str:
        return _series(row, sweep_text)

    made: dict[str, list[str]] = {}
    envs = sorted({r["env"] for r in report["returns"]})
    for env in envs:
        refs = [r for r in report["returns"] if r["env"] == env and r["reference"]]
        rows = [r for r in report["returns"] if r["env"] == env and not r["reference"]]
        files = made.setdefault(env, [])
        ratios = sorted({r["ratio"] for r in rows})
        # Return vs data ratio per sampler (Figure 5), and the exploitation gap per sampler
        # (Figure 3's single model vs ensemble).
        if len(ratios) > 1:
            files.append(_vs_ratio(plt, out, rows, lambda r: r["iqm"]["point"], f"{env}",
                                   "real-env return (IQM, 95% CI)", f"return_vs_ratio_{_safe(env)}.png", label,
                                   band=lambda r: (r["iqm"]["ci_low"], r["iqm"]["ci_high"]), references=refs))
        gaps = [r for r in rows if r["exploitation_gap"] is not None]
        if gaps:
            files.append(_vs_ratio(plt, out, gaps, lambda r: r["exploitation_gap"], f"{env}: exploitation gap",
                                   "in-model minus real-env return", f"exploitation_gap_{_safe(env)}.png", label,
                                   zero_line=True))
        # Learning curves, one panel per ratio: real (solid) and in-model (dashed) return.
        curves = [c for c in report["curves"] if c["env"] == env and c.get("env_steps")]
        ref_curves = [c for c in curves if c["ratio"] is None]
        curves = [c for c in curves if c["ratio"] is not None]
        draws = len({c.get("seed", 0) for c in curves}) > 1
        if curves:
            fig, axes = plt.subplots(1, len(ratios), figsize=(4.5 * len(ratios), 3.6), squeeze=False)
            for ax, ratio in zip(axes[0], ratios):
                ordered = sorted((c for c in curves if c["ratio"] == ratio), key=lambda c: (label(c), c.get("seed", 0)))
                for i, c in enumerate(ordered):
                    color, name = f"C{i}", label(c) + (f" seed {c.get('seed', 0)}" if draws else "")
                    if c.get("real_return"):
                        ax.plot(c["env_steps"], c["real_return"], color=color, label=f"{name} real")
                    if c.get("in_model_return"):
                        ax.plot(c["env_steps"], c["in_model_return"], color=color, ls="--",
                                label=f"{name} in-model")
                for j, c in enumerate(ref_curves):  # online: its training episodes are real ones
                    ys = c.get("real_return") or c.get("in_model_return")
                    ax.plot(c["env_steps"], ys, color="black", ls=":", lw=1.2,
                            label=f"{label(c)} (real env)" if j == 0 else None)
                ax.set_title(f"{env}, {_pct(ratio)}% of data")
                ax.set_xlabel("env steps (in the world models)")
                ax.set_ylabel("return")
            axes[0][0].legend(fontsize=7)
            files.append(_save(plt, fig, out, f"learning_curves_{_safe(env)}.png"))
    return made


def render_markdown(report: dict, plots: dict[str, list[str]]) -> str:
    sweep_text = _sweep_text(report)
    rows = report["returns"]
    # Optional columns, only where a study has them: other sweep values, several draws.
    swept = any(r.get("sweep") for r in rows)
    drawn = [r for r in rows if len(r.get("draws") or []) > 1]

    def cols(r: dict) -> str:
        return f"{r['env']} | {r['sampler']} | " + (f"{sweep_text(r.get('sweep')) or '–'} | " if swept else "")

    lines = ["# powerkit report", "", f"{report['runs']} run(s). Returns are real-env returns of the trained agents "
             "acting greedily (per seed: the mean over its evaluation episodes), aggregated over seeds with rliable: "
             "IQM, mean and median with 95% stratified-bootstrap confidence intervals. The intervals cover agent "
             "seeds only: a row's dataset and ensemble are one draw (the Draws table, where there is one, shows "
             "each draw apart). *sampled*: the mean return of the same agents sampling their actions, on as many "
             "episodes.", ""]
    notes = [f"Skipped: {reason}" for reason in report.get("skipped", [])]
    notes += [f"Warning: {warning}" for warning in report.get("warnings", [])]
    lines += [f"- {note}" for note in notes] + ([""] if notes else [])
    head = "| env | sampler | " + ("sweep | " if swept else "")
    rule = "|---|---|" + ("---|" if swept else "")
    lines += ["## Real-env return", "",
              head + "% data | transitions | seeds | " + ("draws | " if drawn else "")
              + "IQM [95% CI] | mean [95% CI] | median | sampled | random |",
              rule + "---:|---:|---:|" + ("---:|" if drawn else "") + "---|---|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {cols(r)}{_pct(r['ratio'])} | {_fmt3(r['transitions'], 'd')} | {r['seeds']} | "
                     + (f"{len(r.get('draws') or [])} | " if drawn else "")
                     + f"{_ci(r['iqm'])} | {_ci(r['mean'])} | {_fmt(r['median']['point'])} | "
                     f"{_fmt(r.get('return_mean_sampled'))} | {_fmt(r['random_return_mean'])} |")
    if drawn:
        lines += ["", "## Draws", "",
                  "Rows with more than one top-level `seed`: each seed is a draw (its own dataset, world-model "
                  "ensemble and agents). Each draw's IQM is over its agents' seed means; *pooled* aggregates "
                  "every agent of every draw as one set of runs (the row above).", "",
                  head + "% data | draw (seed) | seeds | IQM [95% CI] | mean [95% CI] |",
                  rule + "---:|---|---:|---|---|"]
        for r in drawn:
            for d in r["draws"]:
                lines.append(f"| {cols(r)}{_pct(r['ratio'])} | {d['seed']} | {d['seeds']} | "
                             f"{_ci(d['iqm'])} | {_ci(d['mean'])} |")
            lines.append(f"| {cols(r)}{_pct(r['ratio'])} | pooled | {r['seeds']} | {_ci(r['iqm'])} | {_ci(r['mean'])} |")
    for env, files in plots.items():
        for f in files:
            lines += ["", f"![{f}]({f})"]
    if report.get("pictures"):
        lines += ["", "## Pictures", "",
                  "Visual runs: `open_loop.png`, real frames of an episode at 1, 5, 20 and 50 steps beside each "
                  "member's frames predicted open loop on the same actions; `episode.gif`, one real-env evaluation "
                  "episode."]
        for run in report["pictures"]:
            lines += ["", f"**{run['name']}** ({run['env']}, {run['sampler']})", ""]
            lines += [f"![{Path(f).name}]({f})" for f in run["files"]]
    wms = report["world_models"]
    wm_swept = any(w.get("sweep") for w in wms)
    wm_drawn = len({w.get("seed", 0) for w in wms}) > 1
    lines += ["", "## World models (L2 loss over members)", "",
              "MSE over [next_obs, reward] in the env's units, of each member's kept (best-validation) "
              "params on the whole split; ½·MSE is the paper prototype's `mean(optax.l2_loss)`. val: the "
              "episodes held out to stop training (so biased low); test: rows of the full dataset the "
              "subsample left out (none at 100%). Steps: the median member's gradient steps; stopped: by "
              "patience or by the step cap. Open loop @10: the members' median error of the 10th observation "
              "predicted from an episode's start on its recorded actions, over the observations' variance "
              "(0 exact, ~2 unrelated): validation episodes, or below 100% (a subsample of single rows has "
              "none) the left-out rows' episodes; `val_`/`test_open_loop_error` in results.json have more "
              "horizons.", "",
              "| env | % data | " + ("sweep | " if wm_swept else "") + ("draw (seed) | " if wm_drawn else "")
              + "transitions | members | train MSE mean | train MSE median | val MSE mean | val MSE median "
              "| val ½·MSE mean | test MSE mean | test MSE median | open loop @10 | steps | stopped | diverged |",
              "|---|---:|" + ("---|" if wm_swept else "") + ("---:|" if wm_drawn else "")
              + "---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|"]
    for w in wms:
        stops = ", ".join(f"{n} {r}" for r, n in (w.get("stop_reasons") or {}).items()) or "–"
        lines.append(f"| {w['env']} | {w['ratio']:g} | " + (f"{sweep_text(w.get('sweep')) or '–'} | " if wm_swept else "")
                     + (f"{w.get('seed', 0)} | " if wm_drawn else "")
                     + f"{w['transitions']} | {w['members']} | "
                     f"{w['train_loss_mean']:.3g} | {w['train_loss_median']:.3g} | "
                     f"{w['val_loss_mean']:.3g} | {w['val_loss_median']:.3g} | {_fmt3(w.get('val_half_mse_mean'))} | "
                     f"{_fmt3(w.get('test_loss_mean'))} | {_fmt3(w.get('test_loss_median'))} | "
                     f"{_fmt3(w.get('open_loop_10'))} | {_fmt3(w.get('steps_median'), '.0f')} | {stops} | {_fmt3(w.get('diverged'), 'd')} |")
    lines += ["", "## Exploitation gap", "",
              "In-model return (training episodes) minus real-env return (evaluation episodes after each "
              "chunk), averaged over the second half of training. A single world model (`wm`) is "
              "exploitable where an ensemble is not: its gap should be the larger.", "",
              "| env | % data | sampler | " + ("sweep | " if swept else "") + "gap | IQM real return |",
              "|---|---:|---|" + ("---|" if swept else "") + "---:|---:|"]
    for r in sorted((r for r in rows if not r["reference"]), key=lambda r: (
            r["env"], r["ratio"], r["sampler"] != SINGLE_MODEL, r["sampler"],
                                         sweep_text(r.get("sweep")))):
        lines.append(f"| {r['env']} | {r['ratio']:g} | {r['sampler']} | "
                     + (f"{sweep_text(r.get('sweep')) or '–'} | " if swept else "")
                     + f"{_fmt(r['exploitation_gap'])} | {_fmt(r['iqm']['point'])} |")
    if report.get("imagined"):
        lines += ["", "## Imagined whole episodes", "",
                  "Each policy's mean return over whole imagined episodes in each world-model member (the "
                  "members the agent trained in, from its start states), beside its real-env return; *agent* "
                  "is the mean over seeds. Members that do not rank the zero-action and random policies as "
                  "the real env does give the agent a reward signal it cannot learn the task from.", "",
                  "| run | env | sampler | policy | imagined, per member | real | members ordering zero action "
                  "vs random as real |", "|---|---|---|---|---|---:|---|"]
        for run in report["imagined"]:
            orders = run.get("orders_zero_action_and_random_as_real")
            ordered = "–" if orders is None else f"{sum(orders)} of {len(orders)}"
            for i, p in enumerate(run["policies"]):
                lines.append(f"| {Path(run['run_dir']).name} | {run['env']} | {run['sampler']} | {p['policy']} | "
                             + ", ".join(_fmt(x) for x in p["imagined_per_member"])
                             + f" | {_fmt(p['real'])} | {ordered if i == 0 else ''} |")
    lines += _reference_lines(report, sweep_text)
    return "\n".join(lines) + "\n"


def _score_text(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def _reference_lines(report: dict, sweep_text) -> list[str]:
    """The section scoring each row against the online baseline and the behaviour checkpoints."""
    scored, behavior = report.get("against_references") or [], report.get("behavior") or {}
    if not scored:
        return []
    refs = {(r["env"], r["sampler"]): r for r in report["returns"] if r["reference"]}
    names = sorted({name for row in scored for name in row["vs_online"]})
    lines = ["", "## Against the references", "",
             "Each row's IQM as a fraction of a reference, both measured from the random policy's return "
             "(1.0: as good as the reference; 0: no better than random). *online*: the same agent trained in the "
             "real env for the same env steps (no dataset, so no ratio). *behaviour*: the curated data's behaviour "
             "checkpoints (their median and best mean return; each draw curates its own, the first draw's shown).",
             ""]
    for env, b in sorted(behavior.items()):
        online = "; ".join(f"{name} IQM {_fmt(r['iqm']['point'])} over {r['seeds']} seed(s), "
                           + ("at least" if r["iqm"]["point"] >= b["median"] else "**below**")
                           + " the median behaviour checkpoint" for (e, name), r in sorted(refs.items()) if e == env)
        lines.append(f"- {env}: behaviour checkpoints (draw {b['seed']}) median {_fmt(b['median'])}, best "
                     f"{_fmt(b['best'])}" + (f"; {online}" if online else "; no online baseline") + ".")
    swept = any(r.get("sweep") for r in scored)
    lines += ["", "| env | sampler | " + ("sweep | " if swept else "") + "% data | IQM | "
              + "".join(f"vs {n} | " for n in names) + "vs median behaviour | vs best behaviour |",
              "|---|---|" + ("---|" if swept else "") + "---:|---:|" + "---:|" * len(names) + "---:|---:|"]
    for r in scored:
        lines.append(f"| {r['env']} | {r['sampler']} | " + (f"{sweep_text(r.get('sweep')) or '–'} | " if swept else "")
                     + f"{_pct(r['ratio'])} | {_fmt(r['iqm'])} | "
                     + "".join(f"{_score_text(r['vs_online'].get(n))} | " for n in names)
                     + f"{_score_text(r['vs_median_behavior'])} | {_score_text(r['vs_best_behavior'])} |")
    return lines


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
    for run in report.get("pictures", []):  # the run directories' own files, linked from the report
        run["files"] = [os.path.relpath(f, out) for f in run["files"]]
    atomic_write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
    path = out / "report.md"
    atomic_write_text(path, render_markdown(report, plots))
    return path
