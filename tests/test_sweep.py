"""Sweeps (grid cells, stage reuse, dry run, resume), vmapped seeds, data ratios and the
report, on experiments/tiny/sweep.yaml (2 samplers × 2 ratios × 2 seeds)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from powerkit.cli import main
from powerkit.manifest import ManifestError, check_manifest, load_sweep

SWEEP = Path(__file__).parent.parent / "experiments" / "tiny" / "sweep.yaml"
CELLS = ["sampler=wm,ratio=20", "sampler=wm,ratio=100", "sampler=dr,ratio=20", "sampler=dr,ratio=100"]


def test_sweep_cells_are_the_grid_each_validated():
    cells = load_sweep(SWEEP)
    assert [c.id for c in cells] == CELLS
    assert cells[1].values == {"sampler.plugin": "wm", "dataset.params.ratio": 100}
    assert cells[2].resolved.manifest.sampler.plugin == "dr"
    assert cells[2].resolved.params_of("dataset").ratio == 20
    assert "sweep" not in cells[0].resolved.data  # a cell is a plain, reproducible manifest


def test_a_problem_of_some_cells_names_them_and_a_shared_one_appears_once():
    with pytest.raises(ManifestError) as e:
        load_sweep(SWEEP, ["sampler.params.member=0"])  # wm has `member`, dr does not
    hint = ("unknown field: a param of sampler plugin 'wm', not of 'dr' "
            "(if it is left over from switching plugins, clear the old params with sampler.params=null)")
    assert e.value.problems == [
        f"sampler.params.member: {hint} (sweep cell sampler=dr,ratio=20)",
        f"sampler.params.member: {hint} (sweep cell sampler=dr,ratio=100)",
    ]
    # Structured: each names its cell (id and sweep values) and the override that set the value.
    first = e.value.records[0]
    assert (first.cell_id, first.cell) == ("sampler=dr,ratio=20", {"sampler.plugin": "dr", "dataset.params.ratio": 20})
    assert (first.override, first.line, first.file) == ("sampler.params.member=0", None, str(SWEEP))
    assert first.format_text() == (f"{SWEEP}: sampler.params.member: {hint} (override sampler.params.member=0) "
                                   "(sweep cell sampler=dr,ratio=20)")
    with pytest.raises(ManifestError) as e:
        load_sweep(SWEEP, ["evaluate.seedz=3"])
    assert e.value.problems == ["evaluate.seedz: unknown field (did you mean 'seeds'?)"]
    assert e.value.records[0].cell_id is None  # shared by every cell: no cell to name


def line_of(text: str, needle: str) -> tuple[int, int]:
    at = text.index(needle)
    return text.count("\n", 0, at) + 1, at - (text.rfind("\n", 0, at) + 1) + 1


def test_a_bad_swept_value_is_positioned_in_the_sweep_section_and_names_its_cells(tmp_path):
    text = SWEEP.read_text().replace("dataset.params.ratio: [20, 100]", "dataset.params.ratio: [20, 101]")
    path = tmp_path / "sweep.yaml"
    path.write_text(text)
    with pytest.raises(ManifestError) as e:
        load_sweep(path)
    records = e.value.records
    assert [p.cell_id for p in records] == ["sampler=wm,ratio=101", "sampler=dr,ratio=101"]
    line, column = line_of(text, "101")  # on the sweep key's line, at the cell's value
    assert line == line_of(text, "dataset.params.ratio:")[0]
    for p in records:
        assert (p.path, p.line, p.column, p.override) == ("dataset.params.ratio", line, column, None)
        assert p.message == "Input should be less than or equal to 100 (got 101)"
    assert records[1].format_text() == (f"{path}:{line}:{column}: dataset.params.ratio: Input should be less than "
                                        "or equal to 100 (got 101) (sweep cell sampler=dr,ratio=101)")
    assert e.value.problems[0] == ("dataset.params.ratio: Input should be less than or equal to 100 (got 101) "
                                   "(sweep cell sampler=wm,ratio=101)")
    # A key that cannot be swept is named at its key.
    path.write_text(SWEEP.read_text() + "  name: [a, b]\n")
    with pytest.raises(ManifestError) as e:
        load_sweep(path)
    [p] = e.value.records
    assert (p.path, p.message, p.line, p.column) == ("sweep.name", "cannot be swept", text.count("\n") + 1, 3)


def with_include(tmp_path: Path, entries: str) -> tuple[Path, str]:
    text = SWEEP.read_text() + "  include:\n" + entries
    path = tmp_path / "sweep.yaml"
    path.write_text(text)
    return path, text


def test_include_adds_sub_grids_after_the_grid(tmp_path):
    path, _ = with_include(tmp_path, "    - {seed: 1, dataset.params.ratio: [20]}\n"
                                     "    - {agent.params.lr: [1e-3, 3e-4], sampler.plugin: dr}\n")
    cells = load_sweep(path)
    # An entry's keys take its values (a scalar is one value), every other grid key all the
    # grid's; ids keep the grid's key order and append the entry's own keys.
    assert [c.id for c in cells] == CELLS + [
        "sampler=wm,ratio=20,seed=1", "sampler=dr,ratio=20,seed=1",
        "sampler=dr,ratio=20,lr=0.001", "sampler=dr,ratio=20,lr=0.0003",
        "sampler=dr,ratio=100,lr=0.001", "sampler=dr,ratio=100,lr=0.0003"]
    drawn = cells[4]
    assert drawn.values == {"sampler.plugin": "wm", "dataset.params.ratio": 20, "seed": 1}
    assert drawn.resolved.manifest.seed == 1 and "sweep" not in drawn.resolved.data
    assert cells[0].resolved.manifest.seed == 0
    assert cells[8].resolved.params_of("agent").lr == pytest.approx(1e-3)
    assert cells[8].resolved.params_of("dataset").ratio == 100


def test_a_key_that_several_include_entries_name_keeps_its_short_name(tmp_path):
    # Adding an entry that repeats a key must not rename the cells already run (their run
    # directories are how a study resumes).
    path, _ = with_include(tmp_path, "    - {sampler.plugin: dr, evaluate.seeds: 3}\n"
                                     "    - {sampler.plugin: dr, evaluate.seeds: 3, agent.params.lr: 1e-3}\n")
    ids = [c.id for c in load_sweep(path)][len(CELLS):]
    assert ids == ["sampler=dr,ratio=20,seeds=3", "sampler=dr,ratio=100,seeds=3",
                   "sampler=dr,ratio=20,seeds=3,lr=0.001", "sampler=dr,ratio=100,seeds=3,lr=0.001"]


def test_bad_include_entries_are_positioned_and_validate_names_them(tmp_path, capsys):
    # A bad value: at the value in the entry, with the cells that have it.
    path, text = with_include(tmp_path, "    - {seed: 1, dataset.params.ratio: [20, 101]}\n")
    with pytest.raises(ManifestError) as e:
        load_sweep(path)
    line, column = line_of(text, "101")
    assert [(p.cell_id, p.path, p.line, p.column) for p in e.value.records] == [
        ("sampler=wm,ratio=101,seed=1", "dataset.params.ratio", line, column),
        ("sampler=dr,ratio=101,seed=1", "dataset.params.ratio", line, column)]
    # An unknown key is the cell's usual unknown field, at the entry's value.
    path, text = with_include(tmp_path, "    - {agent.params.lrr: 0.1}\n")
    with pytest.raises(ManifestError) as e:
        load_sweep(path)
    line, column = line_of(text, "0.1}")
    assert {(p.message, p.line, p.column) for p in e.value.records} == {
        ("unknown field (did you mean 'lr'?)", line, column)}
    assert [p.cell_id for p in e.value.records] == [c + ",lrr=0.1" for c in CELLS]
    # A cell the grid already has, a non-mapping, an empty list: each at its entry.
    path, text = with_include(tmp_path, "    - {dataset.params.ratio: 100}\n")
    [p] = check_manifest(path).problems
    assert (p.path, p.line, p.column) == ("sweep.include[0]", *line_of(text, "{dataset.params.ratio: 100}"))
    assert p.message == "adds 2 cell(s) the sweep already has: sampler=wm,ratio=100, sampler=dr,ratio=100"
    path, text = with_include(tmp_path, "    - {seed: 0}\n")  # the manifest's own seed: the same runs
    [p] = check_manifest(path).problems
    assert p.path == "sweep.include[0]" and "sampler=wm,ratio=20,seed=0 (the same manifest as sampler=wm,ratio=20)" in p.message
    path, text = with_include(tmp_path, "    - 3\n    - {seed: []}\n")
    assert main(["validate", str(path)]) == 2
    out = "".join(capsys.readouterr())
    line, column = line_of(text, "- 3\n")
    assert f"{path}:{line}:{column + 2}: sweep.include[0]: expected a mapping of override keys to a value" in out
    line, column = line_of(text, "[]}")
    assert f"{path}:{line}:{column}: sweep.include[1].seed: expected a value or a non-empty list of values" in out
    path, text = with_include(tmp_path, "    - {name: other}\n")
    [p] = check_manifest(path).problems
    assert (p.path, p.message, p.line) == ("sweep.include[0].name", "cannot be swept", line_of(text, "name: other")[0])


def test_a_manifest_built_in_code_gets_the_same_sweep_rules():
    import yaml
    from pydantic import ValidationError

    from powerkit.manifest import Manifest

    data = yaml.safe_load(SWEEP.read_text())
    data["sweep"]["include"] = [{"name": "other"}, {"seed": []}]
    with pytest.raises(ValidationError) as e:
        Manifest.model_validate(data)
    assert "include[0].name: cannot be swept; include[1].seed: expected a value or a non-empty list" in str(e.value)


def test_a_value_listed_twice_in_the_grid_is_refused(tmp_path):
    path = tmp_path / "sweep.yaml"
    path.write_text(SWEEP.read_text().replace("sampler.plugin: [wm, dr]", "sampler.plugin: [wm, wm]"))
    [p] = check_manifest(path).problems
    assert p.path == "sweep" and p.message == "the grid has cell sampler=wm,ratio=20 twice: a value is listed twice"


def test_dry_run_lists_the_cells_and_runs_nothing(tmp_path, capsys):
    assert main(["run", str(SWEEP), "--dry-run", "--out", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert "4 run(s)" in out
    for cell in CELLS:
        assert str(tmp_path / "s" / cell) in out
    assert not (tmp_path / "s").exists()


def test_only_keeps_the_named_cells_and_refuses_an_unknown_one(tmp_path, capsys):
    """--only runs a subset of the grid (in the manifest's order); a cell id that is not in it
    is an error listing the cells."""
    assert main(["run", str(SWEEP), "--dry-run", "--out", str(tmp_path / "s"),
                 "--only", CELLS[2], "--only", CELLS[0]]) == 0
    out = capsys.readouterr().out
    assert "2 run(s)" in out and out.index(CELLS[0]) < out.index(CELLS[2]) and CELLS[1] not in out
    assert main(["run", str(SWEEP), "--dry-run", "--only", "sampler=dr,ratio=7"]) == 2
    err = capsys.readouterr().err
    assert "--only 'sampler=dr,ratio=7': no such cell" in err and all(c in err for c in CELLS)


def test_seeds_with_holdout_early_stopping_are_accepted():
    # Each seed selects its own checkpoint (tests/test_pipeline.py runs it); validate once refused it.
    cells = load_sweep(SWEEP, ["world_model.ensemble.holdout=2", "evaluate.seeds=2"])
    assert cells and all(c.resolved.manifest.world_model.ensemble.holdout == 2
                         and c.resolved.manifest.evaluate.seeds == 2 for c in cells)


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory, stage_cache):
    out = tmp_path_factory.mktemp("sweep") / "tiny"
    assert main(["run", str(SWEEP), "--out", str(out), "--cache", str(stage_cache), "--report"]) == 0
    return out


def results(cell_dir: Path) -> dict:
    return json.loads((cell_dir / "results.json").read_text())


def test_every_cell_has_its_run_directory(sweep_run):
    for cell in CELLS:
        r = results(sweep_run / cell)
        sampler, ratio = cell.split(",")
        assert r["agent"]["sampler"] == sampler.split("=")[1]
        assert r["dataset"]["ratio"] == float(ratio.split("=")[1])
        assert r["sweep"] == {"sampler.plugin": sampler.split("=")[1], "dataset.params.ratio": int(ratio.split("=")[1])}


def test_expensive_stages_are_made_once_and_reused(sweep_run):
    stages = {cell: json.loads((sweep_run / cell / "stages.json").read_text()) for cell in CELLS}
    # One dataset for all four cells (made by the first); one ensemble per ratio (made by wm's cells).
    assert ["cached" in stages[c]["dataset"] for c in CELLS] == [False, True, True, True]
    assert ["cached" in stages[c]["world_models"] for c in CELLS] == [False, False, True, True]
    assert stages["sampler=dr,ratio=20"]["world_models"]["cached"] != stages["sampler=dr,ratio=100"]["world_models"]["cached"]


def test_ratio_subsamples_the_world_models_training_data(sweep_run):
    r20, r100 = results(sweep_run / CELLS[0]), results(sweep_run / CELLS[1])
    full = r20["dataset"]["full_transitions"]
    assert full == r100["dataset"]["full_transitions"] >= 10000  # whole episodes: at least those asked for
    assert r20["dataset"]["transitions"] == round(0.2 * full) and r100["dataset"]["transitions"] == full
    # The ensembles train on their subsample: under the same step cap and eval interval, whole
    # epochs of a smaller training split end at other steps (a shared split would not).
    assert r20["world_models"]["steps"] != r100["world_models"]["steps"]


def test_seeds_are_independent_agents_aggregated_with_rliable(sweep_run):
    from scipy import stats

    ev = results(sweep_run / "sampler=dr,ratio=100")["eval"]
    assert ev["seeds"] == 2 and len(ev["returns"]) == 2 and len(ev["returns"][0]) == 8
    seed_means = np.asarray(ev["seed_return_means"])
    np.testing.assert_allclose(seed_means, np.mean(ev["returns"], 1))
    agg = ev["aggregate"]
    assert agg["seeds"] == 2
    assert agg["iqm"]["point"] == pytest.approx(stats.trim_mean(seed_means, 0.25))
    assert agg["median"]["point"] == pytest.approx(np.median(seed_means))
    for m in ("iqm", "mean", "median"):
        assert agg[m]["ci_low"] <= agg[m]["point"] <= agg[m]["ci_high"]
    # The IQM of every episode pooled is named so, apart from rliable's IQM over seeds.
    assert ev["return_iqm_over_episodes"] == pytest.approx(stats.trim_mean(np.ravel(ev["returns"]), 0.25))
    assert "return_iqm" not in ev
    # The same agents sampling their actions, on as many episodes from the same start states.
    assert np.shape(ev["returns_sampled"]) == (2, 8)
    np.testing.assert_allclose(ev["seed_return_means_sampled"], np.mean(ev["returns_sampled"], 1))
    assert ev["return_mean_sampled"] == pytest.approx(np.mean(ev["returns_sampled"]))
    assert ev["aggregate_sampled"]["seeds"] == 2 and ev["deterministic"] is True
    curve = results(sweep_run / "sampler=dr,ratio=100")["agent"]["curve"]
    assert len(curve["env_steps"]) == len(curve["real_return"]) == len(curve["in_model_return"]) == 3
    assert len(curve["real_return_per_seed"][0]) == 2


def test_report_numbers_are_the_runs_results(sweep_run):
    report = json.loads((sweep_run / "report.json").read_text())
    assert report["runs"] == 4
    rows = {(r["sampler"], r["ratio"]): r for r in report["returns"]}
    for cell in CELLS:
        r = results(sweep_run / cell)
        row = rows[(r["agent"]["sampler"], r["dataset"]["ratio"])]
        assert row["iqm"] == r["eval"]["aggregate"]["iqm"]
        assert row["seed_return_means"] == r["eval"]["seed_return_means"]
        assert row["transitions"] == r["dataset"]["transitions"]
        assert row["return_mean_sampled"] == pytest.approx(np.mean(r["eval"]["seed_return_means_sampled"]))
        assert row["sweep"] == {} and [d["seed"] for d in row["draws"]] == [0]
        curve = r["agent"]["curve"]
        half = len(curve["env_steps"]) // 2
        gap = np.mean(np.subtract(curve["in_model_return"], curve["real_return"])[half:])
        assert row["exploitation_gap"] == pytest.approx(gap)
    wm = {w["ratio"]: w for w in report["world_models"]}
    r20 = results(sweep_run / CELLS[0])["world_models"]
    assert wm[20.0]["val_loss_mean"] == pytest.approx(r20["val_mse_mean"])  # per-member MSE on each split
    assert wm[20.0]["train_loss_median"] == pytest.approx(np.median(r20["train_mse"]))
    md = (sweep_run / "report.md").read_text()
    for name in report["plots"]["CartPole-v1"]:
        assert (sweep_run / name).stat().st_size > 1000 and f"]({name})" in md
    iqm = rows[("dr", 100.0)]["iqm"]["point"]
    assert f"| CartPole-v1 | dr | 100 | {rows[('dr', 100.0)]['transitions']} | 2 | {iqm:.1f} [" in md


def test_report_json_format_prints_the_same_numbers(sweep_run, capsys):
    assert main(["report", str(sweep_run), "--format", "json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((sweep_run / "report.json").read_text())
    assert printed["returns"] == saved["returns"]


def test_running_a_finished_sweep_again_skips_every_cell(sweep_run, stage_cache, capsys):
    before = {c: (sweep_run / c / "results.json").stat().st_mtime_ns for c in CELLS}
    assert main(["run", str(SWEEP), "--out", str(sweep_run), "--cache", str(stage_cache)]) == 0
    assert "already finished" in capsys.readouterr().err
    assert before == {c: (sweep_run / c / "results.json").stat().st_mtime_ns for c in CELLS}


def test_report_of_a_directory_without_runs_is_a_clear_error(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 1
    assert "no results.json" in capsys.readouterr().err


def test_report_skips_a_foreign_or_damaged_results_json_and_says_so(sweep_run, tmp_path, capsys):
    import shutil

    study = tmp_path / "study"
    shutil.copytree(sweep_run / CELLS[0], study / "good")
    (study / "foreign").mkdir()
    (study / "foreign" / "results.json").write_text('{"name": 1}')
    (study / "broken").mkdir()
    (study / "broken" / "results.json").write_text("garbage{")
    assert main(["report", str(study), "--format", "json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["runs"] == 1
    assert json.loads(captured.out)["warnings"] == []
    assert "warning: skipped" in captured.err and "foreign/results.json: not a powerkit results.json" in captured.err
    assert "broken/results.json: not valid JSON" in captured.err
    # Nothing usable at all: an error, in either format.
    assert main(["report", str(study / "foreign"), "--format", "json"]) == 1
    assert "no results.json of a finished run" in capsys.readouterr().err


def test_report_warns_when_a_cell_pools_runs_of_different_manifests(sweep_run, tmp_path, capsys):
    import shutil

    study = tmp_path / "study"
    shutil.copytree(sweep_run / CELLS[0], study / "a")
    shutil.copytree(sweep_run / CELLS[0], study / "b")
    other = json.loads((study / "b" / "results.json").read_text())
    other["name"] = "lr-sweep"
    (study / "b" / "results.json").write_text(json.dumps(other))
    assert main(["report", str(study), "--format", "json"]) == 0
    captured = capsys.readouterr()
    [row] = json.loads(captured.out)["returns"]
    assert len(row["runs"]) == 2 and row["manifests"] == sorted([other["name"], results(sweep_run / CELLS[0])["name"]])
    assert "pools runs of 2 manifests" in captured.err


def write_run(root: Path, name: str, seed: int, sweep: dict | None, seed_means: list[float],
              sampler: str = "dr", ratio: float = 5.0, sampled: bool = True,
              first_seed: int | None = None, manifest: str | None = None) -> None:
    """A minimal results.json; ``sweep=None``, ``sampled=False`` and ``first_seed=None`` are an
    older run's; ``manifest`` is the run directory's manifest.yaml, if any."""
    ev = {"env": "CartPole-v1", "return_mean": float(np.mean(seed_means)), "random_return_mean": 20.0,
          "seed_return_means": seed_means}
    if sampled:
        ev["seed_return_means_sampled"] = [m - 10.0 for m in seed_means]
    r = {"name": "study", "seed": seed, "eval": ev, "dataset": {"ratio": ratio, "transitions": 100},
         "agent": {"sampler": sampler}, "world_models": {"train_loss": [1.0, 2.0], "val_loss": [1.0 + seed, 2.0]}}
    if sweep is not None:
        r["sweep"] = sweep
    if first_seed is not None:
        r["agent"]["first_seed"] = first_seed
    (root / name).mkdir(parents=True)
    (root / name / "results.json").write_text(json.dumps(r))
    if manifest is not None:
        (root / name / "manifest.yaml").write_text(manifest)


def test_a_run_that_adds_seeds_pools_with_the_first_and_one_that_repeats_them_is_named(tmp_path, capsys):
    from powerkit.evaluate.aggregate import aggregate_seeds

    setting = "name: study\nseed: 0\nsampler:\n  plugin: dr_prob\n  params:\n    p: {p}\nevaluate:\n  seeds: 3\n"
    added = setting.format(p=0.1) + "  first_seed: 3\n"
    write_run(tmp_path / "more", "first", 0, {}, [1.0, 2.0, 3.0], "dr_prob", first_seed=0, manifest=setting.format(p=0.1))
    write_run(tmp_path / "more", "added", 0, {}, [4.0, 5.0, 6.0], "dr_prob", first_seed=3, manifest=added)
    assert main(["report", str(tmp_path / "more"), "--format", "json"]) == 0
    out = json.loads(capsys.readouterr().out)
    [row] = out["returns"]
    assert out["warnings"] == [] and row["seeds"] == 6
    assert row["iqm"] == aggregate_seeds(np.array([4.0, 5.0, 6.0, 1.0, 2.0, 3.0]))["iqm"]

    # The same agents twice (no first_seed), and another p pooled as if it were a seed.
    write_run(tmp_path / "twice", "a", 0, {}, [1.0, 2.0, 3.0], "dr_prob", first_seed=0, manifest=setting.format(p=0.1))
    write_run(tmp_path / "twice", "b", 0, {}, [1.0, 2.0, 3.0], "dr_prob", first_seed=0, manifest=setting.format(p=0.1))
    write_run(tmp_path / "twice", "c", 1, {}, [7.0, 8.0, 9.0], "dr_prob", first_seed=0, manifest=setting.format(p=0.2))
    assert main(["report", str(tmp_path / "twice"), "--format", "json"]) == 0
    warnings = json.loads(capsys.readouterr().out)["warnings"]
    assert any("trained the same agents" in w and "twice/a" in w and "twice/b" in w and "'0', '1', '2'" in w
               for w in warnings), warnings
    assert any("differ in more than the seed (sampler.params.p)" in w for w in warnings), warnings
    assert not any("twice/c" in w for w in warnings if "same agents" in w)  # another draw, not a repeat


def test_report_rows_are_sweep_values_and_draws_are_shown_apart_and_pooled(tmp_path):
    from powerkit.evaluate.aggregate import aggregate_seeds
    from powerkit.report import build_report, render_markdown

    cell = {"sampler.plugin": "dr", "dataset.params.ratio": 5}
    write_run(tmp_path, "a", 0, cell, [100.0, 120.0, 130.0])
    write_run(tmp_path, "b", 1, {**cell, "seed": 1}, [200.0, 220.0, 230.0])  # a second draw: pooled with a
    write_run(tmp_path, "c", 0, {**cell, "agent.params.lr": 0.001}, [10.0, 12.0])  # another setting: its own row
    write_run(tmp_path, "d", 0, None, [50.0, 60.0], sampler="wm", ratio=20.0, sampled=False)  # an older run
    report = build_report([tmp_path])
    plain, lr, old = report["returns"]
    assert (plain["sweep"], lr["sweep"], old["sweep"]) == ({}, {"agent.params.lr": 0.001}, {})
    assert lr["seed_return_means"] == [10.0, 12.0] and lr["return_mean_sampled"] == pytest.approx(1.0)
    assert old["return_mean_sampled"] is None and len(old["draws"]) == 1
    # Each draw aggregated over its own agents; the row pools every agent of every draw.
    assert [(d["seed"], d["seeds"]) for d in plain["draws"]] == [(0, 3), (1, 3)]
    assert plain["draws"][1]["iqm"] == aggregate_seeds(np.array([200.0, 220.0, 230.0]))["iqm"]
    assert plain["seeds"] == 6 and plain["iqm"] == aggregate_seeds(np.array([100.0, 120, 130, 200, 220, 230]))["iqm"]
    # Each draw has its own ensemble; an agent setting shares the draw's.
    assert [(w["ratio"], w["seed"]) for w in report["world_models"]] == [(5.0, 0), (5.0, 1), (20.0, 0)]
    md = render_markdown(report, {})
    assert "| env | sampler | sweep | % data | transitions | seeds | draws | IQM [95% CI] |" in md
    assert f"| CartPole-v1 | dr | lr=0.001 | 5 | 100 | 2 | 1 | {lr['iqm']['point']:.1f} [" in md
    assert "| CartPole-v1 | wm | – | 20 | 100 | 2 | 1 | 55.0 [50.0, 60.0] | 55.0 [50.0, 60.0] | 55.0 | – | 20.0 |" in md
    draws = md[md.index("## Draws"):md.index("## World models")]
    assert f"| CartPole-v1 | dr | – | 5 | 1 | 3 | {plain['draws'][1]['iqm']['point']:.1f} [" in draws
    assert f"| CartPole-v1 | dr | – | 5 | pooled | 6 | {plain['iqm']['point']:.1f} [" in draws
    assert "lr=0.001" not in draws  # only rows with several draws


def test_an_online_baseline_is_a_reference_row_and_every_row_is_scored_against_it(tmp_path):
    from powerkit.report import build_report, render_markdown, write_report

    for ratio, means in ((1.0, [40.0, 50.0]), (100.0, [80.0, 100.0])):
        write_run(tmp_path, f"dr{ratio:g}", 0, {"dataset.params.ratio": ratio}, means, ratio=ratio)
    data = json.loads((tmp_path / "dr1" / "results.json").read_text())
    data["dataset"]["behavior_returns"] = [20.0, 60.0, 120.0]
    (tmp_path / "dr1" / "results.json").write_text(json.dumps(data))
    # An agent trained online: no dataset, no world models (an older one has no trained_in).
    online = {"name": "study", "seed": 0, "sweep": {"agent.plugin": "ppo_online"},
              "eval": {"env": "CartPole-v1", "return_mean": 100.0, "random_return_mean": 20.0,
                       "seed_return_means": [100.0, 100.0]},
              "agent": {"plugin": "ppo_online", "sampler": None,
                        "curve": {"env_steps": [1, 2], "in_model_return": [30.0, 90.0], "real_return": [25.0, 100.0]}}}
    (tmp_path / "online").mkdir()
    (tmp_path / "online" / "results.json").write_text(json.dumps(online))

    report = build_report([tmp_path])
    ref = report["returns"][-1]  # after the ratios
    assert ref["reference"] and ref["ratio"] is None and ref["sampler"] == "ppo_online"
    assert report["behavior"]["CartPole-v1"] == {"seed": 0, "returns": [20.0, 60.0, 120.0], "median": 60.0,
                                                 "best": 120.0}
    scored = {r["ratio"]: r for r in report["against_references"]}
    assert set(scored) == {1.0, 100.0, None}
    # The online baseline is scored against the behaviour checkpoints, not against itself.
    assert scored[None]["vs_online"] == {} and scored[None]["vs_best_behavior"] == pytest.approx(0.8)
    iqm = scored[1.0]["iqm"]
    assert scored[1.0]["vs_online"]["ppo_online"] == pytest.approx((iqm - 20.0) / (100.0 - 20.0))
    assert scored[1.0]["vs_best_behavior"] == pytest.approx((iqm - 20.0) / (120.0 - 20.0))
    assert scored[1.0]["vs_median_behavior"] == pytest.approx((iqm - 20.0) / (60.0 - 20.0))
    md = render_markdown(report, {})
    assert "| CartPole-v1 | ppo_online | agent=ppo_online | – | – | 2 |" in md
    refs = md[md.index("## Against the references"):]
    assert "ppo_online IQM 100.0 over 2 seed(s), at least the median behaviour checkpoint" in refs
    assert "| CartPole-v1 | ppo_online | agent=ppo_online | – | 100.0 | – | 2.00 | 0.80 |" in refs
    assert f"| CartPole-v1 | dr | – | 1 | {iqm:.1f} | {scored[1.0]['vs_online']['ppo_online']:.2f} |" in refs
    gap = md[md.index("## Exploitation gap"):md.index("## Against")]
    assert "ppo_online" not in gap  # its training episodes are real: there is no gap to show
    written = write_report([tmp_path], tmp_path / "out")  # the plots draw the reference line
    assert (tmp_path / "out" / "return_vs_ratio_CartPole-v1.png").exists() and written.exists()
