"""Manifests: one YAML file per experiment, validated against the registered plugins.

Loading goes YAML → OmegaConf (dotlist overrides merged, ``${...}`` interpolations
resolved) → a plain container → pydantic: first the framework's :class:`Manifest` model,
then each stage's ``params`` against the params model of the plugin that stage names.
Every problem found is reported at once, each a :class:`Problem`: the dotted YAML path and a
message (``dotted.yaml.path: message``), and where it is written — file, line and column of
the YAML node, or the ``--set`` override or sweep cell that put the value there.

Nothing here imports JAX, so ``powerkit validate`` stays fast and works without it.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pydantic.json_schema import models_json_schema

from powerkit.errors import PowerkitError
from powerkit.registry import Component, Registry, UnknownComponentError, get_registry

Loc = tuple[str | int, ...]


# --- the framework's own models --------------------------------------------------------


class StageSpec(BaseModel):
    """One stage of the pipeline: which plugin runs it, and that plugin's params."""

    model_config = ConfigDict(extra="forbid")

    plugin: str = Field(..., description="Name of a registered component of this stage's kind.")
    params: dict[str, Any] = Field(
        default_factory=dict, description="Validated by the plugin's own params model."
    )

    @field_validator("params", mode="before")
    @classmethod
    def _empty_params(cls, value: Any) -> Any:
        # `params:` with every line commented out is YAML null; it means "all defaults".
        return {} if value is None else value


class EnsembleSpec(BaseModel):
    """How many world-model members the agent trains in, and how many extra to hold out."""

    model_config = ConfigDict(extra="forbid")

    members: int = Field(10, ge=1, description="Ensemble size M, trained in one vmapped program.")
    holdout: int = Field(
        0, ge=0, description="K extra members, trained on the held-out split with their own seeds, "
        "that the agent never trains in; rolled out at every interval for early stopping (paper §4.3).",
    )
    routing: Literal["grouped", "gather"] = Field(
        "grouped", description="How a batch of envs in different members is stepped: grouped moves "
        "observations to member weights (one batched matmul per layer); gather fetches each env's "
        "weights (the slow reference).",
    )


class EarlyStoppingSpec(BaseModel):
    """Checkpoint selection from the hold-out members' returns (needs ensemble.holdout > 0)."""

    model_config = ConfigDict(extra="forbid")

    watch: Literal["holdout_lcb", "holdout_mean"] = Field(
        "holdout_lcb",
        description="holdout_lcb: mean minus std of the per-member returns (a rising spread across "
        "hold-out members signals overfitting, §4.3); holdout_mean: the mean alone.",
    )
    patience: int | None = Field(
        None, ge=1, description="Stop training after this many intervals without improvement; "
        "None trains to the end and still selects the best checkpoint.",
    )
    episodes: int = Field(8, ge=1, description="Episodes per hold-out member at each interval.")


class AgentStage(StageSpec):
    """The agent stage also sets early stopping, which the framework owns."""

    early_stopping: EarlyStoppingSpec = Field(default_factory=EarlyStoppingSpec)


class WorldModelStage(StageSpec):
    """The world-model stage also sets the ensemble, which the framework (not the plugin) owns."""

    ensemble: EnsembleSpec = Field(default_factory=EnsembleSpec)
    project_observations: bool = Field(
        True, description="Clip predicted observations to the observation space's finite bounds and keep "
        "known (cos, sin) pairs on the unit circle (Acrobot, Pendulum), as the real env does.",
    )
    start_states: Literal["episode_starts", "all"] = Field(
        "episode_starts", description="Where imagined episodes start: episode_starts: the dataset's "
        "episode start states (the real env's reset distribution, as Algorithm 1 rolls out); all: any "
        "observation of the dataset (HalfCheetah's models are far worse in the first ~30 steps after "
        "a reset, where the data has few rows, than later in an episode).",
    )
    episode_steps: int | None = Field(
        None, ge=1, description="Truncate the agent's imagined episodes after this many steps (bootstrapped "
        "from the value, as a time limit), at most the real env's episode length; None: full-length episodes, "
        "as Algorithm 1 rolls out. For models that drift long before the real episode ends. Evaluators "
        "(hold-out members, eval.imagined) still play whole episodes; the in-model returns logged in "
        "training are of the short ones (so the exploitation gap compares unlike lengths).",
    )
    known_reward: bool = Field(
        False, description="The members learn the reward less the part that is a known function of the "
        "action (the env's reward_term: Brax locomotion's control cost w·|a|²), and the world-model env adds "
        "that part back on the agent's own action, exactly, as termination comes from the env's known rule. "
        "The world models' reward metrics are then of the learned part. False: the members learn the whole "
        "reward, as the paper's do. Needs a reward_term registered for the env.",
    )
    data_bounds_margin: float | None = Field(
        None, ge=0, description="Also clip predicted observations to the box of the training data's "
        "observations, widened on each side by this fraction of its width; None: off. For unbounded "
        "spaces (Brax), where one member's error can otherwise carry a rollout to states no real "
        "episode reaches and rewards of millions.",
    )


class EvaluateStage(StageSpec):
    """The evaluate stage also sets how many agents are trained (seeds) and how often the
    real env is visited while they train (for learning curves only, never for selection)."""

    seeds: int = Field(
        1, ge=1, description="Independent agents trained vmapped in one program (own init and "
        "sampler state, shared world models), each evaluated on `params.episodes` real-env episodes; "
        "their returns are aggregated with rliable (IQM, mean, median, 95% bootstrap CIs).",
    )
    first_seed: int = Field(
        0, ge=0, description="Index of the first agent seed: the run trains seeds `first_seed` … "
        "`first_seed + seeds - 1` of the run's seed sequence, so a later run adds seeds to a study: "
        "`first_seed: 3, seeds: 3` trains the same agents as seeds 3-5 of `seeds: 6` (the dataset and "
        "world models, keyed by the manifest seed, come from the stage cache). With one seed at 0 the "
        "agent stage's key itself, as before this field.",
    )
    seed_parallelism: Literal["auto", "vmap", "loop"] = Field(
        "auto", description="vmap: every seed in one vmapped program (the choice on a GPU, where memory "
        "allows); loop: one seed after another through one compiled single-seed program (2.5x faster "
        "on a 2-core CPU, see benchmarks/seeds.py); auto: vmap on an accelerator, loop on a CPU.",
    )
    curve_episodes: int = Field(
        8, ge=0, description="Real-env episodes per seed after every training chunk, for the "
        "learning curve and the exploitation gap in reports; 0 turns it off. Never used to select.",
    )
    imagined_episodes: int = Field(
        8, ge=0, description="After evaluation, whole imagined episodes per world-model member of the "
        "evaluated agent, the random and (continuous actions) the zero-action policy, set beside their "
        "real returns (results.json's eval.imagined): whether the members rank the policies as the "
        "real env does. 0 turns it off. Never used to select.",
    )


class Manifest(BaseModel):
    """A whole experiment: a name, a seed, and one spec per stage."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(
        ..., pattern=r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$",
        description="Run directory name: runs/<name>/<run id>/. Letters, digits, _, . and -, "
        "not starting with '.' (., .. and hidden names such as the stage cache's .cache).",
    )
    seed: int = Field(0, description="Root PRNG seed of the run.")
    env: StageSpec
    dataset: StageSpec | None = Field(
        None, description="The transitions to learn from; needed by every agent but those that train online.")
    world_model: WorldModelStage | None = Field(
        None, description="The world-model ensemble; needed by agents that train in world models.")
    sampler: StageSpec | None = Field(
        None, description="The level sampler choosing members; needed by agents that train in world models.")
    agent: AgentStage
    evaluate: EvaluateStage
    sweep: dict[str, list[Any]] | None = Field(
        None, description="A grid over override keys, e.g. {sampler.plugin: [wm, dr], "
        "dataset.params.ratio: [5, 100]}: `powerkit run` runs every cell, one run directory each, "
        "reusing cached stages whose inputs are identical. `include:` adds cells beyond the grid: a "
        "list of sub-grids, e.g. [{seed: 1, dataset.params.ratio: [1, 5]}], each crossing its keys' "
        "values (a scalar is one value) with every grid key it does not name.",
    )

    @field_validator("name", mode="before")
    @classmethod
    def _name_stays_inside_runs(cls, value: Any) -> Any:
        # Checked before the pattern, which also refuses these, so the message says why.
        if isinstance(value, str) and value.startswith("."):
            if value in (".", ".."):
                where = "runs/ itself" if value == "." else "the folder above runs/"
                why = f"runs/{value}/ is {where}, not a folder inside it"
            else:
                why = ("names starting with '.' are kept for powerkit's own folders under runs/ "
                       "(runs/.cache is the stage cache)")
            raise ValueError(f"{value!r} cannot name a run directory: {why}; "
                             "start the name with a letter, a digit, '_' or '-'")
        return value

    @field_validator("sweep")
    @classmethod
    def _sweep_lists(cls, value):
        # The same rules `validate` reports with positions (``sweep_problems``), for a manifest
        # built in code.
        problems = sweep_problems(value or {})
        if problems:
            raise ValueError("; ".join(f"{p.path.removeprefix('sweep.')}: {p.message}" for p in problems))
        return value

    def cross_stage_problems(self) -> list[tuple[Loc, str]]:
        """Rules that span stages (each reported at the path a user would change)."""
        problems = []
        holdout = self.world_model.ensemble.holdout if self.world_model is not None else 0
        if "early_stopping" in self.agent.model_fields_set and holdout == 0:
            problems.append((("agent", "early_stopping"),
                             "needs hold-out members: set world_model.ensemble.holdout > 0"))
        return problems


# Top-level keys a sweep cannot set: the manifest's name is the study's, and a cell has no sweep.
_UNSWEEPABLE = ("sweep", "name")

# Manifest stage -> registry kind. The same today; kept apart so a stage can be renamed.
STAGE_KINDS: dict[str, str] = {
    "env": "env",
    "dataset": "dataset",
    "world_model": "world_model",
    "sampler": "sampler",
    "agent": "agent",
    "evaluate": "evaluate",
}


@dataclass(frozen=True)
class Problem:
    """One thing ``powerkit validate`` reports: an error, or a warning that does not stop a run.

    ``path`` is the dotted YAML path of the offending value (``""`` for a problem with the
    file or an override as a whole); ``line`` and ``column`` (1-based) are where its YAML node
    starts — the key for an unknown field or a section, the mapping that lacks it for a
    missing key, else the value. A value put there by a ``--set`` override has no position:
    ``override`` names it instead. A problem only some sweep cells have names the cell
    (``cell_id`` and ``cell``, its sweep values); a swept value's own problem is positioned at
    that value in the ``sweep:`` section.
    """

    message: str
    path: str = ""
    file: str | None = None
    line: int | None = None
    column: int | None = None
    severity: Literal["error", "warning"] = "error"
    override: str | None = None
    cell_id: str | None = None
    cell: Mapping[str, Any] | None = None
    # Where to look in the YAML: the path as a tuple (None: not a path in the manifest) and
    # which node of it a problem points at ("value", "key", or "parent" for a missing key).
    loc: Loc | None = dataclasses.field(default=None, repr=False, compare=False)
    anchor: Literal["value", "key", "parent"] = dataclasses.field(default="value", repr=False, compare=False)

    @property
    def body(self) -> str:
        """``path: message`` (or what the problem is about, when it is not a YAML path)."""
        if self.path:
            return f"{self.path}: {self.message}"
        if self.override is not None:
            return f"override '{self.override}': {self.message}"
        return self.message

    @property
    def labels(self) -> str:
        """What a position cannot say: the override that set the value, the sweep cell."""
        out = f" (override {self.override})" if self.override is not None and self.path else ""
        return out + (f" (sweep cell {self.cell_id})" if self.cell_id else "")

    @property
    def text(self) -> str:
        """The line of :attr:`ManifestError.problems`: ``dotted.path: message``, no position
        or override (a problem with the file itself starts with the file, as it always has)."""
        cell = f" (sweep cell {self.cell_id})" if self.cell_id else ""
        if not self.path and self.override is None and self.file is not None:
            where = f"line {self.line}, column {self.column}: " if self.line is not None else ""
            return f"{self.file}: {where}{self.message}{cell}"
        return self.body + cell

    @property
    def where(self) -> str:
        """``file:line:column``, ``file`` without a position, ``""`` without a file."""
        if self.file is None:
            return ""
        return self.file + (f":{self.line}:{self.column}" if self.line is not None else "")

    def format_text(self) -> str:
        """``file:line:column: path: message``, the way compilers and linters print problems."""
        head = f"{self.where}: " if self.where else ""
        return head + ("warning: " if self.severity == "warning" else "") + self.body + self.labels

    def format_github(self) -> str:
        """A GitHub Actions workflow command: ``::error file=F,line=L,col=C::path: message``."""
        props = []
        if self.file is not None:
            props.append(f"file={_gh_escape(self.file, prop=True)}")
            if self.line is not None:
                props += [f"line={self.line}", f"col={self.column}"]
        head = f"::{self.severity}" + (" " + ",".join(props) if props else "")
        return f"{head}::{_gh_escape(self.body + self.labels)}"

    def to_dict(self) -> dict[str, Any]:
        """The JSON shape of one problem (``powerkit validate --format json``)."""
        return {
            "file": self.file, "line": self.line, "column": self.column, "path": self.path or None,
            "message": self.message, "severity": self.severity, "override": self.override,
            "cell": None if self.cell_id is None else {"id": self.cell_id, "values": _plain(self.cell or {})},
        }


def _gh_escape(text: str, prop: bool = False) -> str:
    # The escapes of GitHub's workflow-command parser (actions/toolkit, command.ts).
    text = text.replace("%", "%25").replace("\r", "%0D").replace("\n", "%0A")
    return text.replace(":", "%3A").replace(",", "%2C") if prop else text


class ManifestError(PowerkitError):
    """A manifest that cannot be loaded or does not validate.

    ``records`` holds every :class:`Problem` (errors, and the warnings found beside them);
    ``problems`` the errors as ``dotted.path: message`` lines, without positions.
    """

    def __init__(self, problems: Sequence[str | Problem] | str | Problem):
        items = [problems] if isinstance(problems, (str, Problem)) else list(problems)
        self.records: list[Problem] = [p if isinstance(p, Problem) else Problem(p) for p in items]
        self.problems: list[str] = [p.text for p in self.records if p.severity == "error"]
        super().__init__("\n".join(self.problems))


@dataclass(frozen=True)
class ResolvedManifest:
    """A validated manifest: overrides and interpolations applied, params validated."""

    manifest: Manifest
    params: dict[str, BaseModel]
    components: dict[str, Component]
    data: dict[str, Any]
    source: Path | None = None
    warnings: tuple[str, ...] = ()  # problems that do not stop a run (a section the agent ignores)
    warning_records: tuple[Problem, ...] = ()  # the same, as positioned Problems

    @property
    def requires(self) -> frozenset[str]:
        """What the manifest's agent needs from the pipeline (``registry.add(..., requires=)``)."""
        return self.components["agent"].requires

    def params_of(self, stage: str) -> BaseModel:
        """The validated params instance of ``stage`` (e.g. ``"agent"``)."""
        try:
            return self.params[stage]
        except KeyError:
            raise KeyError(f"no stage {stage!r} (stages: {', '.join(self.params)})") from None

    def to_yaml(self) -> str:
        """The resolved manifest as YAML: what a run directory stores as ``manifest.yaml``."""
        return OmegaConf.to_yaml(OmegaConf.create(self.data))


# --- loading ---------------------------------------------------------------------------


def load_manifest(
    path: str | Path, overrides: Sequence[str] = (), registry: Registry | None = None
) -> ResolvedManifest:
    """Load, override, resolve and validate a manifest file; :class:`ManifestError` if not valid.

    ``overrides`` are OmegaConf dotlist entries such as ``agent.params.lr=1e-3``.
    """
    path = Path(path)
    origin = _Origin(str(path))
    try:
        cfg = _read_yaml(path)
        origin.read(path, overrides)
        data = _resolve(_apply_overrides(cfg, overrides))
        resolved = validate_manifest(data, registry=registry, source=path)
    except ManifestError as e:
        raise ManifestError(origin.place_all(e.records)) from None
    return _with_warnings(resolved, origin.place_all(resolved.warning_records))


@dataclass(frozen=True)
class SweepCell:
    """One run of a sweep: its id (``""`` when the manifest has no sweep), the override
    values that make it, and its validated manifest (without the ``sweep`` section)."""

    id: str
    values: dict[str, Any]
    resolved: ResolvedManifest


@dataclass(frozen=True)
class ManifestCheck:
    """What ``powerkit validate`` finds in one manifest file (see :func:`check_manifest`)."""

    file: str
    cells: list[SweepCell]  # every cell, validated; empty when any cell has an error
    problems: list[Problem]  # errors first, then warnings; positioned
    n_cells: int = 0  # cells in the grid (1 without a sweep; 0 when it was not reached)

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    @property
    def warnings(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "warning"]


def load_sweep(
    path: str | Path, overrides: Sequence[str] = (), registry: Registry | None = None
) -> list[SweepCell]:
    """Every cell of the manifest's ``sweep`` grid, each validated; a manifest without a
    sweep is one cell. Problems of all cells are reported at once (a problem every cell
    shares once, the others with the cell that has them)."""
    check = check_manifest(path, overrides, registry)
    if check.errors:
        raise ManifestError(check.problems)
    return check.cells


def check_manifest(
    path: str | Path, overrides: Sequence[str] = (), registry: Registry | None = None
) -> ManifestCheck:
    """Validate every sweep cell of a manifest file and collect its problems and warnings,
    positioned; never raises :class:`ManifestError` (``powerkit validate`` is built on it)."""
    path = Path(path)
    origin = _Origin(str(path))
    try:
        cfg = _read_yaml(path)
        origin.read(path, overrides)
        cfg = _apply_overrides(cfg, overrides)
        grid, includes = _sweep_grid(cfg)
    except ManifestError as e:
        return ManifestCheck(str(path), [], origin.place_all(e.records))
    base = cfg.copy()
    if "sweep" in base:
        base.pop("sweep")
    names = _short_names(list(grid))
    # A key only include entries name: its short name among all keys, the grid's ids unchanged.
    # Each key once: a key that two entries name is still one key (its short name unchanged).
    extra = list(dict.fromkeys(k for sub in includes for k in sub if k not in grid))
    names.update({k: v for k, v in _short_names(list(grid) + extra).items() if k not in names})
    cells: list[SweepCell] = []
    outcomes: list[tuple[str, dict[str, Any], list[Problem]]] = []
    made: dict[str, str] = {}  # cell id -> its resolved manifest ("" where it failed)
    repeats: dict[int | None, list[str]] = {}  # cells that repeat an earlier one, by include entry
    for values, written, entry in _sweep_cells(grid, includes):
        cell_id = ",".join(f"{names[k]}={_id_value(v)}" for k, v in values.items())
        if cell_id in made:
            repeats.setdefault(entry, []).append(cell_id)
            continue
        here = origin.with_sweep(written)
        cell_cfg = base.copy()
        for key, value in values.items():
            OmegaConf.update(cell_cfg, key, value, merge=False)
        try:
            resolved = validate_manifest(_resolve(cell_cfg), registry=registry, source=path)
        except ManifestError as e:
            made[cell_id] = ""
            outcomes.append((cell_id, values, here.place_all(e.records)))
            continue
        text = resolved.to_yaml()
        same = next((other for other, t in made.items() if t == text), None)
        made[cell_id] = text
        if same is not None and entry is not None:  # e.g. {seed: 0} where the manifest's seed is 0
            repeats.setdefault(entry, []).append(f"{cell_id} (the same manifest as {same})")
            continue
        warnings = here.place_all(resolved.warning_records)
        cells.append(SweepCell(cell_id, values, _with_warnings(resolved, warnings)))
        outcomes.append((cell_id, values, warnings))
    # Two cells in one run directory: an error at the include entry (or the grid) that repeats.
    entry_problems = [
        Problem(f"the grid has cell {ids[0]} twice: a value is listed twice", path="sweep", loc=("sweep",))
        if entry is None else
        Problem(f"adds {len(ids)} cell(s) the sweep already has: {', '.join(ids)}",
                path=f"sweep.include[{entry}]", loc=("sweep", "include", entry))
        for entry, ids in repeats.items()]
    problems = _merge_cells(outcomes) + origin.place_all(entry_problems)
    problems.sort(key=lambda p: p.severity != "error")
    failed = any(p.severity == "error" for p in problems)
    return ManifestCheck(str(path), [] if failed else cells, problems, len(outcomes))


# A sweep axis: its values, each with where it is written in the sweep section.
_Axis = list[tuple[Any, Loc]]


def _sweep_grid(cfg: DictConfig) -> tuple[dict[str, list[Any]], list[dict[str, _Axis]]]:
    """The grid (key -> values) and each ``include`` entry's own axes, checked."""
    if cfg.get("sweep") is None:
        return {}, []
    sweep = _resolve(OmegaConf.create({"sweep": cfg.sweep}))["sweep"]
    problems = sweep_problems(sweep)
    if problems:
        raise ManifestError(problems)
    include = sweep.pop("include", None) or []
    return {str(k): v for k, v in sweep.items()}, [_include_axes(j, entry) for j, entry in enumerate(include)]


def sweep_problems(sweep: Any) -> list[Problem]:
    """What is wrong with a ``sweep:`` section (a mapping of override keys to value lists,
    plus an optional ``include:`` list of sub-grids), each at its path."""
    if not isinstance(sweep, dict):
        return [Problem("expected a mapping of override keys to non-empty lists, "
                        "e.g. {sampler.plugin: [wm, dr], dataset.params.ratio: [5, 100]}",
                        path="sweep", loc=("sweep",))]
    grid = {k: v for k, v in sweep.items() if k != "include"}
    problems = [Problem("cannot be swept", path=f"sweep.{k}", loc=("sweep", k), anchor="key")
                for k in grid if str(k).split(".")[0] in _UNSWEEPABLE]
    problems += [Problem("expected a non-empty list of values, e.g. [wm, dr]", path=f"sweep.{k}",
                         loc=("sweep", k)) for k, v in grid.items() if not (isinstance(v, list) and v)]
    if "include" not in sweep:
        return problems
    include = sweep["include"]
    if not (isinstance(include, list) and include):
        problems.append(Problem("expected a non-empty list of cells to add, e.g. "
                                "[{seed: 1, dataset.params.ratio: [1, 5]}]",
                                path="sweep.include", loc=("sweep", "include")))
    elif not grid:
        problems.append(Problem("adds cells to a grid, and the sweep has none: give the grid's keys "
                                "beside it (a list of values each)", path="sweep.include",
                                loc=("sweep", "include"), anchor="key"))
    else:
        for j, entry in enumerate(include):
            at = ("sweep", "include", j)
            if not (isinstance(entry, dict) and entry):
                problems.append(Problem("expected a mapping of override keys to a value or a list of values, "
                                        "e.g. {seed: 1, dataset.params.ratio: [1, 5]}",
                                        path=f"sweep.include[{j}]", loc=at))
                continue
            for k, v in entry.items():
                key, path = str(k), f"sweep.include[{j}].{k}"
                if key.split(".")[0] in _UNSWEEPABLE:
                    problems.append(Problem("cannot be swept", path=path, loc=at + (key,), anchor="key"))
                elif v == []:
                    problems.append(Problem("expected a value or a non-empty list of values, e.g. 1 or [1, 5]",
                                            path=path, loc=at + (key,)))
    return problems


def _include_axes(j: int, entry: dict) -> dict[str, _Axis]:
    """An include entry's keys as axes (checked by ``sweep_problems``): a list is its values,
    anything else one value."""
    at = ("sweep", "include", j)
    return {str(k): [(x, at + (str(k), i)) for i, x in enumerate(v)] if isinstance(v, list) else [(v, at + (str(k),))]
            for k, v in entry.items()}


def _sweep_cells(grid: dict[str, list[Any]], includes: list[dict[str, _Axis]]
                 ) -> list[tuple[dict[str, Any], list[tuple[Loc, Loc]], int | None]]:
    """Every cell: the grid's, then each include entry's (its axes replacing the grid's, in the
    grid's key order, its own keys after them), as ``(values, [(key, where written)], entry)``;
    no sweep is one cell without values."""
    import itertools

    axes = {k: [(v, ("sweep", k, i)) for i, v in enumerate(vs)] for k, vs in grid.items()}
    cells = []
    for entry, sub in [(None, {})] + list(enumerate(includes)):
        these = {**axes, **sub}  # an updated key keeps its place: ids read like the grid's
        for combo in itertools.product(*these.values()):
            values = {k: v for k, (v, _) in zip(these, combo)}
            cells.append((values, [(_key_loc(k), loc) for k, (_, loc) in zip(these, combo)], entry))
    return cells


def _merge_cells(outcomes: list[tuple[str, dict[str, Any], list[Problem]]]) -> list[Problem]:
    """One list for all cells: a problem every cell has once, the others with their cell."""
    def same(p: Problem) -> tuple:
        return (p.severity, p.file, p.line, p.column, p.path, p.message, p.override)

    counts: dict[tuple, int] = {}
    for _, _, problems in outcomes:
        for k in dict.fromkeys(same(p) for p in problems):
            counts[k] = counts.get(k, 0) + 1
    out: dict[tuple, Problem] = {}
    for cell_id, values, problems in outcomes:
        for p in problems:
            if cell_id and counts[same(p)] != len(outcomes):
                p = replace(p, cell_id=cell_id, cell=values)
            out.setdefault((same(p), p.cell_id), p)
    return sorted(out.values(), key=lambda p: p.severity != "error")


def _with_warnings(resolved: ResolvedManifest, warnings: Sequence[Problem]) -> ResolvedManifest:
    return replace(resolved, warning_records=tuple(warnings), warnings=tuple(w.text for w in warnings))


def _short_names(keys: list[str]) -> dict[str, str]:
    """The shortest dotted suffix of each key that tells it apart from the others; a
    stage's plugin is named by its stage (``sampler.plugin`` → ``sampler``)."""
    out = {}
    for key in keys:
        parts = key.split(".")
        if len(parts) == 2 and parts[1] == "plugin" and sum(k.split(".")[0] == parts[0] for k in keys if k.endswith(".plugin")) == 1:
            out[key] = parts[0]
            continue
        for n in range(1, len(parts) + 1):
            short = ".".join(parts[-n:])
            if sum(k == short or k.endswith("." + short) for k in keys) == 1:
                break
        out[key] = short
    return out


def _id_value(value: Any) -> str:
    text = str(value).replace("/", "_").replace(" ", "")
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in text)


def validate_manifest(
    data: Mapping[str, Any], registry: Registry | None = None, source: Path | None = None
) -> ResolvedManifest:
    """Validate an already-resolved manifest container (see :func:`load_manifest`)."""
    registry = get_registry() if registry is None else registry
    if not isinstance(data, Mapping):
        raise ManifestError(f"a manifest must be a mapping, got {type(data).__name__}")
    file = None if source is None else str(source)
    problems: list[tuple[Loc, str, str]] = []  # (loc, message, anchor)
    manifest: Manifest | None = None
    try:
        manifest = Manifest.model_validate(data)
    except ValidationError as e:
        problems += _pydantic_problems(e, (), Manifest)

    params: dict[str, BaseModel] = {}
    components: dict[str, Component] = {}
    # Plugin checks run even when the framework-level model failed elsewhere, so a user
    # sees every problem in one pass; a stage whose shape is wrong was reported above.
    for stage, kind in STAGE_KINDS.items():
        spec = data.get(stage)
        if not isinstance(spec, Mapping) or not isinstance(spec.get("plugin"), str):
            continue
        try:
            component = registry.get(kind, spec["plugin"])
        except UnknownComponentError as e:
            problems.append(((stage, "plugin"), str(e), "value"))
            continue
        components[stage] = component
        raw = spec.get("params")
        raw = {} if raw is None else raw
        if not isinstance(raw, Mapping):
            continue
        try:
            # The context lets a params model look names up (a score, a network) in this registry.
            params[stage] = component.params.model_validate(raw, context={"registry": registry})
        except ValidationError as e:
            problems += [(loc, _other_plugins_param(registry, kind, component, stage, loc, message), anchor)
                         for loc, message, anchor in _pydantic_problems(e, (stage, "params"), component.params)]

    warnings: list[tuple[Loc, str, str]] = []
    problems += observation_problems(params, data)
    problems += known_reward_problems(params, data, registry)
    if manifest is not None:
        problems += [(loc, message, "value") for loc, message in manifest.cross_stage_problems()]
        if "agent" in components:
            agent_problems, warnings = _requires_problems(manifest, components["agent"])
            problems += agent_problems
    records = _sorted_problems(problems, "error", file) + _sorted_problems(warnings, "warning", file)
    if problems or manifest is None:
        raise ManifestError(records)
    warning_records = tuple(records)
    return ResolvedManifest(
        manifest=manifest, params=params, components=components, data=_plain(data), source=source,
        warnings=tuple(w.text for w in warning_records), warning_records=warning_records,
    )


def known_reward_problems(params: Mapping[str, BaseModel], data: Mapping[str, Any],
                          registry: Registry) -> list[tuple[Loc, str, str]]:
    """``world_model.known_reward`` on an env with no ``reward_term`` registered for its id."""
    world_model = data.get("world_model")
    env_id = getattr(params.get("env"), "env_id", None)
    if not isinstance(world_model, Mapping) or world_model.get("known_reward") is not True or env_id is None:
        return []
    if env_id in registry.names("reward_term"):
        return []
    known = ", ".join(registry.names("reward_term")) or "none"
    return [(("world_model", "known_reward"), f"env {env_id!r} has no known reward term (reward_term components: "
             f"{known}): set it false, or register a reward_term named {env_id!r} in a plugin", "value")]


def observation_problems(params: Mapping[str, BaseModel], data: Mapping[str, Any]) -> list[tuple[Loc, str, str]]:
    """Stages that disagree on what is observed: a world model or dataset over frames (its
    params' ``observes``) on an env of state vectors, or the other way round, a frame size
    the conv encoder and decoder cannot map, an actor-critic for the other kind."""
    from powerkit.config import FRAME_NETWORKS, VECTOR_NETWORKS

    env = params.get("env")
    if env is None:
        return []
    frame_size = getattr(env, "frame_size", None)
    env_sees = "vectors" if frame_size is None else f"{frame_size}x{frame_size} frames (env.params.pixels)"
    env_name = (data.get("env") or {}).get("plugin", "env")
    problems = []
    for stage in ("dataset", "world_model"):
        observes = getattr(params.get(stage), "observes", None)
        name = (data.get(stage) or {}).get("plugin")
        if observes == "frames" and frame_size is None:
            fix = ("set env.params.pixels (a pixel view of the env)" if stage == "world_model"
                   else "give the env a pixel view of the same size (env.params.pixels)")
            problems.append(((stage, "plugin"), f"{stage} '{name}' is over frames, but env '{env_name}' observes "
                             f"state vectors: {fix}, or use a {stage.replace('_', ' ')} over vectors", "value"))
        elif observes == "vectors" and frame_size is not None and stage == "world_model":
            problems.append(((stage, "plugin"), f"world_model '{name}' models state vectors, but the env observes "
                             f"{env_sees}: use world_model: conv, or drop env.params.pixels", "value"))
        divisor = getattr(params.get(stage), "frame_divisor", None)
        if divisor and frame_size is not None and frame_size % divisor:
            below, above = frame_size - frame_size % divisor, frame_size - frame_size % divisor + divisor
            problems.append((("env", "params", "pixels", "size"),
                             f"{frame_size} is not divisible by {divisor}: world_model '{name}' halves a frame "
                             f"three times and upsamples by 4 and 2; use e.g. {below} or {above}", "value"))
    network = getattr(params.get("agent"), "network", None)
    if network in FRAME_NETWORKS and frame_size is None:
        problems.append((("agent", "params", "network"), f"{network!r} is an actor-critic over frames, but the env "
                         "observes state vectors: use network: gru (or mlp)", "value"))
    elif network in VECTOR_NETWORKS and frame_size is not None:
        problems.append((("agent", "params", "network"), f"{network!r} is an actor-critic over state vectors, but "
                         f"the env observes {env_sees}: use network: {FRAME_NETWORKS[0]}", "value"))
    agent_set = getattr(params.get("agent"), "model_fields_set", set())
    for key in ("frames_seen", "torso_channels", "torso_dense"):
        if key in agent_set and frame_size is None:
            problems.append((("agent", "params", key), "sets the actor-critic over frames, but the env observes "
                             "state vectors: remove it", "value"))
    return problems


# Optional manifest sections, and what an agent must require to use each.
OPTIONAL_SECTIONS = {
    "dataset": ("dataset", "learns from a dataset and needs a dataset section: e.g. {plugin: curated}"),
    "world_model": ("world_models", "trains in world models and needs a world_model section: an ensemble "
                                    "to train in, e.g. {plugin: mlp}"),
    "sampler": ("sampler", "trains in world models and needs a sampler section: which member each episode "
                           "runs in, e.g. {plugin: dr}"),
}


def _requires_problems(manifest: Manifest, agent: Component
                       ) -> tuple[list[tuple[Loc, str, str]], list[tuple[Loc, str, str]]]:
    """A section the agent needs but the manifest lacks is a problem (at the mapping that
    lacks it); one it has but the agent ignores is a warning (at the section's key: the run
    goes on without it)."""
    problems, warnings = [], []
    for section, (need, what) in OPTIONAL_SECTIONS.items():
        present = getattr(manifest, section) is not None
        if need in agent.requires and not present:
            problems.append(((section,), f"agent '{agent.name}' {what}", "parent"))
        elif present and need not in agent.requires:
            uses = ", ".join(sorted(agent.requires)) or "nothing"
            ignored = (f"agent '{agent.name}' does not use {need.replace('_', ' ')} "
                       f"(it requires: {uses}); the section is ignored")
            warnings.append(((section,), ignored, "key"))
    return problems, warnings


def _read_yaml(path: Path) -> DictConfig:
    def problem(message: str, **where: Any) -> ManifestError:
        return ManifestError(Problem(message, file=str(path), **where))

    if path.is_dir():
        raise problem(f"is a directory; give a manifest file (e.g. {path}/manifest.yaml)")
    if not path.is_file():
        hint = "" if path.suffix or "/" in str(path) else " (an override needs KEY=VALUE, e.g. agent.params.lr=1e-3)"
        raise problem(f"no such manifest file{hint}")
    try:
        # OmegaConf.load, not yaml.safe_load: it reads `1e-3` as a float and rejects
        # duplicate keys, the same YAML dialect as the dotlist overrides.
        cfg = OmegaConf.load(path)
    except yaml.YAMLError as e:
        raise ManifestError(_yaml_problem(path, e)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise problem(f"cannot read: {e}") from None
    except OmegaConfBaseException as e:
        raise problem(_first_line(e)) from None
    if not isinstance(cfg, DictConfig):
        raise problem("a manifest must be a mapping of keys to values, got a list", line=1, column=1)
    return cfg


def _yaml_problem(path: Path, e: yaml.YAMLError) -> Problem:
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or str(e)
    context = getattr(e, "context", None)
    context_mark = getattr(e, "context_mark", None)
    if context and context_mark is not None:
        problem += f" ({context} at line {context_mark.line + 1})"
    elif context:
        problem += f" ({context})"
    return Problem(f"YAML syntax error: {problem}", file=str(path),
                   line=None if mark is None else mark.line + 1, column=None if mark is None else mark.column + 1)


def _apply_overrides(cfg: DictConfig, overrides: Sequence[str]) -> DictConfig:
    problems = []
    for override in overrides:
        key, sep, _ = override.partition("=")
        if not sep or not key.strip():
            problems.append(Problem("expected KEY=VALUE, e.g. agent.params.lr=1e-3", override=override))
            continue
        try:
            if "[" in key:  # a list item, written as problems name it: world_model.params.hidden_sizes[0]=64
                value = OmegaConf.from_dotlist([f"value={override.partition('=')[2]}"])["value"]
                cfg = cfg.copy()
                OmegaConf.update(cfg, key.strip(), value, merge=True)
            else:
                cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([override]))
        except yaml.YAMLError as e:
            problems.append(Problem(f"cannot parse the value: {_yaml_text(e)}", override=override))
        except (OmegaConfBaseException, TypeError, ValueError) as e:
            problems.append(Problem(_first_line(e), override=override))
    if problems:
        raise ManifestError(problems)
    assert isinstance(cfg, DictConfig)
    return cfg


def _resolve(cfg: DictConfig) -> dict[str, Any]:
    problems: list[Problem] = []
    _check_interpolations(cfg, OmegaConf.to_container(cfg, resolve=False), (), problems)
    if problems:
        raise ManifestError(problems)
    try:
        data = OmegaConf.to_container(cfg, resolve=True)
    except OmegaConfBaseException as e:  # pragma: no cover - the walk above finds these first
        raise ManifestError(Problem(_first_line(e), path=getattr(e, "full_key", "") or "<manifest>"))
    assert isinstance(data, dict)
    return data


def _check_interpolations(node: Any, raw: Any, loc: Loc, problems: list[Problem]) -> None:
    """Resolve every leaf one by one, so each broken ``${...}`` is reported with its path."""
    items = raw.items() if isinstance(raw, dict) else enumerate(raw)
    for key, raw_value in items:
        here = loc + (key,)
        try:
            value = node[key]
        except MissingMandatoryValue:
            problems.append(Problem("missing value (???)", path=_path(here), loc=here))
            continue
        except OmegaConfBaseException as e:
            problems.append(Problem(f"cannot resolve interpolation {raw_value}: {_first_line(e)}",
                                    path=_path(here), loc=here))
            continue
        if isinstance(raw_value, (dict, list)) and isinstance(value, (DictConfig, ListConfig)):
            _check_interpolations(value, raw_value, here, problems)


# --- positions: where each value was written -------------------------------------------


class _Origin:
    """Where a manifest's values come from: the YAML nodes of its file (PyYAML's own marks),
    the ``--set`` overrides, and for a sweep cell, its values in the ``sweep:`` section."""

    def __init__(self, file: str):
        self.file = file
        self.root: yaml.Node | None = None
        self.overrides: list[tuple[str, list[Loc]]] = []  # each override and the paths it sets
        self.sweep: list[tuple[Loc, Loc]] = []  # (swept key, where the cell's value is written)

    def read(self, path: Path, overrides: Sequence[str]) -> None:
        try:
            self.root = yaml.compose(path.read_text(), Loader=yaml.SafeLoader)
        except (yaml.YAMLError, OSError, UnicodeDecodeError):  # positions help; OmegaConf read the file
            self.root = None
        self.overrides = [(o, _override_leaves(o)) for o in overrides]

    def with_sweep(self, sweep: list[tuple[Loc, Loc]]) -> _Origin:
        other = _Origin(self.file)
        other.root, other.overrides, other.sweep = self.root, self.overrides, sweep
        return other

    def place_all(self, problems: Sequence[Problem]) -> list[Problem]:
        """Each problem placed; errors before warnings, each stage's together (in the order
        a manifest is written: name, seed, env, ... evaluate), by line within a stage."""
        placed = [self.place(p) for p in problems]

        def order(p: Problem) -> tuple:
            top = p.loc[0] if p.loc else None
            group = _TOP_ORDER.index(top) if top in _TOP_ORDER else len(_TOP_ORDER)
            return (p.severity != "error", group if p.loc is not None else -1,
                    p.line is None, p.line or 0, p.column or 0)

        return sorted(placed, key=order)

    def place(self, problem: Problem) -> Problem:
        """The problem with its file and position, or the override that set its value."""
        file = self.file if problem.file is None else problem.file
        loc = problem.loc
        if loc is None:  # a problem with the file or an override as a whole
            return replace(problem, file=file)
        in_file = _walk(self.root, loc)[2]

        def sets(leaf: Loc) -> bool:
            # The value at loc was written by whoever set leaf: leaf is loc or above it (a
            # replaced value), or below it where the file has nothing (it made the mapping).
            return bool(loc) and (loc[: len(leaf)] == leaf or (leaf[: len(loc)] == loc and not in_file))

        # Sweep values are applied after the overrides, so they win.
        for leaf, written in self.sweep:
            if sets(leaf):
                line, column = _position(self.root, written, "value")
                return replace(problem, file=file, line=line, column=column)
        for override, leaves in reversed(self.overrides):
            if any(sets(leaf) for leaf in leaves):
                return replace(problem, file=file, override=override, line=None, column=None)
        line, column = _position(self.root, loc, problem.anchor)
        message = problem.message
        _, node, found = _walk(self.root, loc)
        if (found and problem.anchor == "value" and isinstance(node, yaml.ScalarNode) and "${" in node.value
                and node.value not in message):
            message += f" (from {node.value})"  # the file shows the interpolation, not its value
        return replace(problem, file=file, line=line, column=column, message=message)


_MERGE_TAG = "tag:yaml.org,2002:merge"


def _child(node: yaml.Node, part: str | int) -> tuple[yaml.Node | None, yaml.Node] | None:
    """``(key node, value node)`` of ``part`` in a mapping (or ``(None, item)`` in a sequence)."""
    if isinstance(node, yaml.MappingNode):
        merged: list[yaml.Node] = []
        for key, value in node.value:
            if key.tag == _MERGE_TAG:  # `<<: *defaults`: looked in after the mapping's own keys
                merged += value.value if isinstance(value, yaml.SequenceNode) else [value]
            elif isinstance(key, yaml.ScalarNode) and key.value == str(part):
                return key, value
        for other in merged:
            if (hit := _child(other, part)) is not None:
                return hit
    elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and -len(node.value) <= part < len(node.value):
        return None, node.value[part]
    return None


def _walk(root: yaml.Node | None, loc: Loc) -> tuple[yaml.Node | None, yaml.Node | None, bool]:
    """The key and value nodes at ``loc`` (or of its deepest ancestor in the file), and
    whether the file has ``loc`` itself."""
    key, node, i = None, root, 0
    while node is not None and i < len(loc):
        hit = _child(node, loc[i])
        if hit is None and i + 1 < len(loc) and _child(node, loc[i + 1]) is not None:
            i += 1  # pydantic names a union member by its class: not a key in the YAML
            continue
        if hit is None:
            return key, node, False
        (key, node), i = hit, i + 1
    return key, node, node is not None


def _position(root: yaml.Node | None, loc: Loc, anchor: str) -> tuple[int | None, int | None]:
    """1-based ``(line, column)`` of the node a problem at ``loc`` points at."""
    target = loc[:-1] if anchor == "parent" and loc else loc
    key, node, found = _walk(root, target)
    node = key if found and anchor == "key" and key is not None else node
    if node is None:
        return None, None
    return node.start_mark.line + 1, node.start_mark.column + 1


def _key_loc(key: str) -> Loc:
    """``"world_model.params.hidden_sizes[0]"`` → ``("world_model", "params", "hidden_sizes", 0)``."""
    return tuple(int(t[1:-1]) if t.startswith("[") else t for t in re.findall(r"\[-?\d+\]|[^.\[\]]+", key))


def _override_leaves(override: str) -> list[Loc]:
    """The paths an override sets: its key, or each leaf of a mapping it merges in."""
    key, sep, value = override.partition("=")
    if not sep or not key.strip():
        return []
    try:
        parsed = OmegaConf.to_container(OmegaConf.from_dotlist([f"v={value}"]), resolve=False)["v"]
    except (OmegaConfBaseException, yaml.YAMLError, TypeError, ValueError):  # _apply_overrides reports it
        parsed = None

    def leaves(loc: Loc, value: Any) -> list[Loc]:
        if isinstance(value, dict) and value:  # a mapping merges: it sets only its leaves
            return [leaf for k, v in value.items() for leaf in leaves(loc + (k,), v)]
        return [loc]

    return leaves(_key_loc(key.strip()), parsed)


# --- pydantic errors → YAML paths ------------------------------------------------------


def _pydantic_problems(
    error: ValidationError, prefix: Loc, model: type[BaseModel]
) -> list[tuple[Loc, str, str]]:
    """``(loc, message, anchor)`` per error; the anchor is the YAML node a position names."""
    out = []
    for e in error.errors(include_url=False):
        loc = tuple(e["loc"])
        kind = e["type"]
        anchor = "value"
        if kind == "missing":
            message, anchor = "field required", "parent"  # at the mapping that lacks the key
        elif kind == "extra_forbidden":
            message, anchor = "unknown field", "key"
            close = difflib.get_close_matches(str(loc[-1]), _field_names(model, loc[:-1]), n=1)
            if close:
                message += f" (did you mean '{close[0]}'?)"
        elif kind in ("model_type", "dict_type") and len(loc) == 1 and loc[0] in STAGE_KINDS:
            message = (
                "expected a mapping like {plugin: NAME, params: {...}} "
                f"(got {_short_repr(e.get('input'))})"
            )
        else:
            message = e["msg"]
            # Our own validators raise ValueError; pydantic's prefix adds nothing for a user.
            message = message.removeprefix("Value error, ")
            if kind not in ("value_error", "assertion_error") and "input" in e:
                message += f" (got {_short_repr(e['input'])})"
        out.append((prefix + loc, message, anchor))
    return out


def _other_plugins_param(registry: Registry, kind: str, component: Component, stage: str,
                         loc: Loc, message: str) -> str:
    """An unknown param that another plugin of the stage's kind takes is usually left over
    from switching plugins by override (``dataset.plugin=file``): say so, and how to clear it."""
    if not message.startswith("unknown field") or len(loc) != 3:
        return message
    owners = [c.name for c in registry.components(kind)
              if c.name != component.name and c.params is not None and loc[2] in c.params.model_fields]
    if not owners:
        return message
    which = f"plugin '{owners[0]}'" if len(owners) == 1 else "plugins " + ", ".join(f"'{o}'" for o in owners)
    return (f"unknown field: a param of {kind} {which}, not of '{component.name}' "
            f"(if it is left over from switching plugins, clear the old params with {stage}.params=null)")


def _short_repr(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _field_names(model: type[BaseModel], loc: Loc) -> list[str]:
    """Field names (and aliases) of the model found at ``loc`` inside ``model``, for hints."""
    candidates: list[Any] = [model]
    for part in loc:
        nxt: list[Any] = []
        for tp in _flatten(candidates):
            if _is_model(tp):
                if isinstance(part, str) and part in tp.model_fields:
                    nxt.append(tp.model_fields[part].annotation)
                elif part == tp.__name__:  # pydantic tags union members with the class name
                    nxt.append(tp)
                continue
            origin, args = get_origin(tp), get_args(tp)
            if isinstance(part, int) and origin in (list, tuple, set, frozenset, Sequence) and args:
                nxt.append(args[0])
            elif origin in (dict, Mapping) and len(args) == 2:
                nxt.append(args[1])
        candidates = nxt
    names: list[str] = []
    for tp in _flatten(candidates):
        if _is_model(tp):
            for name, field in tp.model_fields.items():
                names.append(name)
                if field.alias and field.alias != name:
                    names.append(field.alias)
    return names


def _flatten(types_: list[Any]) -> list[Any]:
    out = []
    for tp in types_:
        origin = get_origin(tp)
        if origin in (Union, types.UnionType):
            out += _flatten(list(get_args(tp)))
        elif origin is typing.Annotated:
            out += _flatten([get_args(tp)[0]])
        else:
            out.append(tp)
    return out


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


_TOP_ORDER = list(Manifest.model_fields)


def _sorted_problems(problems: list[tuple[Loc, str, str]], severity: Literal["error", "warning"],
                     file: str | None) -> list[Problem]:
    # Grouped in the order a manifest is written (name, seed, env, ... evaluate), so the
    # problems of one stage sit together even though they come from two validation passes.
    def key(item: tuple[Loc, str, str]) -> int:
        top = item[0][0] if item[0] else ""
        return _TOP_ORDER.index(top) if top in _TOP_ORDER else len(_TOP_ORDER)

    return [Problem(msg, path=_path(loc) or "<manifest>", file=file, severity=severity, loc=loc, anchor=anchor)
            for loc, msg, anchor in sorted(problems, key=key)]


def _path(loc: Loc) -> str:
    """``("a", "b", 0, "c")`` → ``"a.b[0].c"``, the key syntax OmegaConf overrides accept."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _first_line(e: BaseException) -> str:
    # OmegaConf appends "full_key: ... object_type=..." lines; the path is given separately.
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def _yaml_text(e: yaml.YAMLError) -> str:
    return getattr(e, "problem", None) or _first_line(e)


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


# --- JSON Schema for editors ----------------------------------------------------------


def manifest_json_schema(registry: Registry | None = None) -> dict[str, Any]:
    """A JSON Schema (2020-12) of manifests, with each stage's params checked per plugin."""
    registry = get_registry() if registry is None else registry
    param_models: list[type[BaseModel]] = []
    for kind in STAGE_KINDS.values():
        for component in registry.components(kind):
            if component.params not in param_models:
                param_models.append(component.params)
    # One call for every model, so their $defs share one namespace (pydantic renames
    # clashing class names) and every "#/$defs/..." ref resolves from the document root.
    # (An optional section's annotation is ``Model | None``: its model is the schema's.)
    stage_models = {stage: next(t for t in _flatten([Manifest.model_fields[stage].annotation]) if _is_model(t))
                    for stage in STAGE_KINDS}
    # Framework-level keys beside plugin/params (world_model.ensemble, evaluate.seeds, ...).
    extra_fields = {stage: {n: f for n, f in model.model_fields.items() if n not in StageSpec.model_fields}
                    for stage, model in stage_models.items()}
    nested = [f.annotation for fields in extra_fields.values() for f in fields.values() if _is_model(f.annotation)]
    ours = [Manifest, StageSpec, *dict.fromkeys(list(stage_models.values()) + nested)]
    models = ours + [m for m in param_models if m not in ours]
    keys, top = models_json_schema(
        [(m, "validation") for m in models], ref_template="#/$defs/{model}"
    )
    defs: dict[str, Any] = top.get("$defs", {})
    ref_name = {m: keys[(m, "validation")]["$ref"].rsplit("/", 1)[-1] for m in models}
    root = defs.pop(ref_name[Manifest])

    for stage, kind in STAGE_KINDS.items():
        components = registry.components(kind)
        base = stage_models[stage]
        properties: dict[str, Any] = {
            "plugin": {
                "type": "string",
                "description": f"A registered {kind} component.",
                **({"enum": [c.name for c in components]} if components else {}),
            },
            "params": {"type": "object", "default": {}, "description": "The plugin's params."},
        }
        for name, field in extra_fields[stage].items():
            if _is_model(field.annotation):
                properties[name] = {"$ref": f"#/$defs/{ref_name[field.annotation]}"}
            else:
                properties[name] = defs[ref_name[base]]["properties"][name]
        branches = []
        for c in components:
            params_ref = {"$ref": f"#/$defs/{ref_name[c.params]}"}
            then: dict[str, Any] = {"properties": {"params": params_ref}}
            if defs.get(ref_name[c.params], {}).get("required"):
                then["required"] = ["params"]
            branches.append(
                {"if": {"properties": {"plugin": {"const": c.name}}, "required": ["plugin"]},
                 "then": then}
            )
        stage_schema: dict[str, Any] = {
            "type": "object",
            "title": base.__name__,
            "description": f"The {stage} stage.",
            "properties": properties,
            "required": ["plugin"],
            "additionalProperties": False,
        }
        if branches:
            stage_schema["allOf"] = branches
        root["properties"][stage] = stage_schema

    # The generic stage models are now inlined per stage; drop their unused defs.
    for model in dict.fromkeys([StageSpec, *stage_models.values()]):
        if model not in param_models:
            defs.pop(ref_name[model], None)
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        **root,
        "title": "powerkit manifest",
        "$defs": defs,
    }
    _admit_interpolations(schema)
    return schema


# What OmegaConf resolves before validation: `${...}` interpolations and the `???` marker.
INTERPOLATION_SCHEMA = {"type": "string", "pattern": r"^(\$\{.+\}|\?\?\?)$",
                        "description": "An OmegaConf interpolation (${...}) or ???, resolved before validation."}


def _admit_interpolations(node: Any) -> None:
    """Let every leaf value also be an interpolation, so an editor using the schema does not
    flag ``episodes: "${dataset.params.checkpoints}"``; `powerkit validate` types the result."""
    if isinstance(node, list):
        for item in node:
            _admit_interpolations(item)
        return
    if not isinstance(node, dict):
        return
    for key, value in node.items():
        if key == "properties" and isinstance(value, dict):
            for name, prop in value.items():
                is_leaf = isinstance(prop, dict) and not {"$ref", "properties", "const"} & prop.keys() \
                    and prop.get("type") != "object"
                if is_leaf and prop.get("type") != "string":
                    value[name] = {"anyOf": [prop, INTERPOLATION_SCHEMA],
                                   **{k: prop[k] for k in ("title", "description", "default") if k in prop}}
                else:
                    _admit_interpolations(prop)
        else:
            _admit_interpolations(value)

