"""Manifests: one YAML file per experiment, validated against the registered plugins.

Loading goes YAML → OmegaConf (dotlist overrides merged, ``${...}`` interpolations
resolved) → a plain container → pydantic: first the framework's :class:`Manifest` model,
then each stage's ``params`` against the params model of the plugin that stage names.
Every problem found is reported at once, each as ``dotted.yaml.path: message``.

Nothing here imports JAX, so ``powerkit validate`` stays fast and works without it.
"""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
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


class EvaluateStage(StageSpec):
    """The evaluate stage also sets how many agents are trained (seeds) and how often the
    real env is visited while they train (for learning curves only, never for selection)."""

    seeds: int = Field(
        1, ge=1, description="Independent agents trained vmapped in one program (own init and "
        "sampler state, shared world models), each evaluated on `params.episodes` real-env episodes; "
        "their returns are aggregated with rliable (IQM, mean, median, 95% bootstrap CIs).",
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


class Manifest(BaseModel):
    """A whole experiment: a name, a seed, and one spec per stage."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(
        ..., pattern=r"^[A-Za-z0-9_.-]+$", description="Run directory name: runs/<name>/<run id>/."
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
        "reusing cached stages whose inputs are identical.",
    )

    @field_validator("sweep")
    @classmethod
    def _sweep_lists(cls, value):
        for key, values in (value or {}).items():
            if not values:
                raise ValueError(f"{key}: give at least one value")
            if key.split(".")[0] in ("sweep", "name"):
                raise ValueError(f"{key}: cannot be swept")
        return value

    def cross_stage_problems(self) -> list[tuple[Loc, str]]:
        """Rules that span stages (each reported at the path a user would change)."""
        problems = []
        holdout = self.world_model.ensemble.holdout if self.world_model is not None else 0
        if "early_stopping" in self.agent.model_fields_set and holdout == 0:
            problems.append((("agent", "early_stopping"),
                             "needs hold-out members: set world_model.ensemble.holdout > 0"))
        if holdout > 0 and self.evaluate.seeds > 1:
            problems.append((("evaluate", "seeds"),
                             "hold-out early stopping selects one checkpoint per run and is not "
                             "available with several seeds yet: use seeds: 1, or holdout: 0"))
        return problems


# Manifest stage -> registry kind. The same today; kept apart so a stage can be renamed.
STAGE_KINDS: dict[str, str] = {
    "env": "env",
    "dataset": "dataset",
    "world_model": "world_model",
    "sampler": "sampler",
    "agent": "agent",
    "evaluate": "evaluate",
}


class ManifestError(PowerkitError):
    """A manifest that cannot be loaded or does not validate; ``problems`` lists every issue."""

    def __init__(self, problems: Sequence[str] | str):
        self.problems: list[str] = [problems] if isinstance(problems, str) else list(problems)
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
    cfg = _read_yaml(path)
    cfg = _apply_overrides(cfg, overrides)
    data = _resolve(cfg)
    return validate_manifest(data, registry=registry, source=path)


@dataclass(frozen=True)
class SweepCell:
    """One run of a sweep: its id (``""`` when the manifest has no sweep), the override
    values that make it, and its validated manifest (without the ``sweep`` section)."""

    id: str
    values: dict[str, Any]
    resolved: ResolvedManifest


def load_sweep(
    path: str | Path, overrides: Sequence[str] = (), registry: Registry | None = None
) -> list[SweepCell]:
    """Every cell of the manifest's ``sweep`` grid, each validated; a manifest without a
    sweep is one cell. Problems of all cells are reported at once (a problem every cell
    shares once, the others with the cell that has them)."""
    import itertools

    path = Path(path)
    cfg = _apply_overrides(_read_yaml(path), overrides)
    grid: dict[str, list[Any]] = {}
    if cfg.get("sweep") is not None:
        sweep = _resolve(OmegaConf.create({"sweep": cfg.sweep}))["sweep"]
        if not isinstance(sweep, dict) or not all(isinstance(v, list) and v for v in sweep.values()):
            raise ManifestError("sweep: expected a mapping of override keys to non-empty lists, "
                                "e.g. {sampler.plugin: [wm, dr], dataset.params.ratio: [5, 100]}")
        bad = [k for k in sweep if str(k).split(".")[0] in ("sweep", "name")]
        if bad:
            raise ManifestError([f"sweep.{k}: cannot be swept" for k in bad])
        grid = {str(k): v for k, v in sweep.items()}
    base = cfg.copy()
    if "sweep" in base:
        base.pop("sweep")
    names = _short_names(list(grid))
    cells: list[SweepCell] = []
    problems: list[tuple[str, list[str]]] = []
    for combo in itertools.product(*grid.values()) if grid else [()]:
        values = dict(zip(grid, combo))
        cell_id = ",".join(f"{names[k]}={_id_value(v)}" for k, v in values.items())
        cell_cfg = base.copy()
        for key, value in values.items():
            OmegaConf.update(cell_cfg, key, value, merge=False)
        try:
            resolved = validate_manifest(_resolve(cell_cfg), registry=registry, source=path)
        except ManifestError as e:
            problems.append((cell_id, e.problems))
            continue
        cells.append(SweepCell(cell_id, values, resolved))
    if problems:
        n_cells = len(cells) + len(problems)
        counts: dict[str, int] = {}
        for _, ps in problems:
            for p in dict.fromkeys(ps):
                counts[p] = counts.get(p, 0) + 1
        out: list[str] = []
        for cell_id, ps in problems:
            for p in ps:
                line = p if counts[p] == n_cells else f"{p} (sweep cell {cell_id})"
                if line not in out:
                    out.append(line)
        raise ManifestError(out)
    return cells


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
    problems: list[tuple[Loc, str]] = []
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
            problems.append(((stage, "plugin"), str(e)))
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
            problems += [(loc, _other_plugins_param(registry, kind, component, stage, loc, message))
                         for loc, message in _pydantic_problems(e, (stage, "params"), component.params)]

    warnings: list[str] = []
    if manifest is not None:
        problems += manifest.cross_stage_problems()
        if "agent" in components:
            agent_problems, warnings = _requires_problems(manifest, components["agent"])
            problems += agent_problems
    if problems or manifest is None:
        raise ManifestError(_sorted_problems(problems))
    return ResolvedManifest(
        manifest=manifest, params=params, components=components,
        data=_plain(data), source=source, warnings=tuple(warnings),
    )


# Optional manifest sections, and what an agent must require to use each.
OPTIONAL_SECTIONS = {
    "dataset": ("dataset", "learns from a dataset and needs a dataset section: e.g. {plugin: curated}"),
    "world_model": ("world_models", "trains in world models and needs a world_model section: an ensemble "
                                    "to train in, e.g. {plugin: mlp}"),
    "sampler": ("sampler", "trains in world models and needs a sampler section: which member each episode "
                           "runs in, e.g. {plugin: dr}"),
}


def _requires_problems(manifest: Manifest, agent: Component) -> tuple[list[tuple[Loc, str]], list[str]]:
    """A section the agent needs but the manifest lacks is a problem; one it has but the
    agent ignores is a warning (the run goes on without it)."""
    problems, warnings = [], []
    for section, (need, what) in OPTIONAL_SECTIONS.items():
        present = getattr(manifest, section) is not None
        if need in agent.requires and not present:
            problems.append(((section,), f"agent '{agent.name}' {what}"))
        elif present and need not in agent.requires:
            warnings.append(f"{section}: agent '{agent.name}' does not use {need.replace('_', ' ')} "
                            f"(it requires: {', '.join(sorted(agent.requires)) or 'nothing'}); the section is ignored")
    return problems, warnings


def _read_yaml(path: Path) -> DictConfig:
    if path.is_dir():
        raise ManifestError(f"{path}: is a directory; give a manifest file (e.g. {path}/manifest.yaml)")
    if not path.is_file():
        hint = "" if path.suffix or "/" in str(path) else " (an override needs KEY=VALUE, e.g. agent.params.lr=1e-3)"
        raise ManifestError(f"{path}: no such manifest file{hint}")
    try:
        # OmegaConf.load, not yaml.safe_load: it reads `1e-3` as a float and rejects
        # duplicate keys, the same YAML dialect as the dotlist overrides.
        cfg = OmegaConf.load(path)
    except yaml.YAMLError as e:
        raise ManifestError(_yaml_problem(path, e)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ManifestError(f"{path}: cannot read: {e}") from None
    except OmegaConfBaseException as e:
        raise ManifestError(f"{path}: {_first_line(e)}") from None
    if not isinstance(cfg, DictConfig):
        raise ManifestError(
            f"{path}: a manifest must be a mapping of keys to values, got a list"
        )
    return cfg


def _yaml_problem(path: Path, e: yaml.YAMLError) -> str:
    mark = getattr(e, "problem_mark", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    problem = getattr(e, "problem", None) or str(e)
    context = getattr(e, "context", None)
    context_mark = getattr(e, "context_mark", None)
    if context and context_mark is not None:
        problem += f" ({context} at line {context_mark.line + 1})"
    elif context:
        problem += f" ({context})"
    return f"{path}: {where}YAML syntax error: {problem}"


def _apply_overrides(cfg: DictConfig, overrides: Sequence[str]) -> DictConfig:
    problems = []
    for override in overrides:
        key, sep, _ = override.partition("=")
        if not sep or not key.strip():
            problems.append(f"override '{override}': expected KEY=VALUE, e.g. agent.params.lr=1e-3")
            continue
        try:
            if "[" in key:  # a list item, written as problems name it: world_model.params.hidden_sizes[0]=64
                value = OmegaConf.from_dotlist([f"value={override.partition('=')[2]}"])["value"]
                cfg = cfg.copy()
                OmegaConf.update(cfg, key.strip(), value, merge=True)
            else:
                cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([override]))
        except yaml.YAMLError as e:
            problems.append(f"override '{override}': cannot parse the value: {_yaml_text(e)}")
        except (OmegaConfBaseException, TypeError, ValueError) as e:
            problems.append(f"override '{override}': {_first_line(e)}")
    if problems:
        raise ManifestError(problems)
    assert isinstance(cfg, DictConfig)
    return cfg


def _resolve(cfg: DictConfig) -> dict[str, Any]:
    problems: list[str] = []
    _check_interpolations(cfg, OmegaConf.to_container(cfg, resolve=False), (), problems)
    if problems:
        raise ManifestError(problems)
    try:
        data = OmegaConf.to_container(cfg, resolve=True)
    except OmegaConfBaseException as e:  # pragma: no cover - the walk above finds these first
        raise ManifestError(f"{getattr(e, 'full_key', '') or '<manifest>'}: {_first_line(e)}")
    assert isinstance(data, dict)
    return data


def _check_interpolations(node: Any, raw: Any, loc: Loc, problems: list[str]) -> None:
    """Resolve every leaf one by one, so each broken ``${...}`` is reported with its path."""
    items = raw.items() if isinstance(raw, dict) else enumerate(raw)
    for key, raw_value in items:
        here = loc + (key,)
        try:
            value = node[key]
        except MissingMandatoryValue:
            problems.append(f"{_path(here)}: missing value (???)")
            continue
        except OmegaConfBaseException as e:
            problems.append(
                f"{_path(here)}: cannot resolve interpolation {raw_value}: {_first_line(e)}"
            )
            continue
        if isinstance(raw_value, (dict, list)) and isinstance(value, (DictConfig, ListConfig)):
            _check_interpolations(value, raw_value, here, problems)


# --- pydantic errors → YAML paths ------------------------------------------------------


def _pydantic_problems(
    error: ValidationError, prefix: Loc, model: type[BaseModel]
) -> list[tuple[Loc, str]]:
    out = []
    for e in error.errors(include_url=False):
        loc = tuple(e["loc"])
        kind = e["type"]
        if kind == "missing":
            message = "field required"
        elif kind == "extra_forbidden":
            message = "unknown field"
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
        out.append((prefix + loc, message))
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
    return (f"unknown field: a param of {kind} plugin '{owners[0]}', not of '{component.name}' "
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


def _sorted_problems(problems: list[tuple[Loc, str]]) -> list[str]:
    # Grouped in the order a manifest is written (name, seed, env, ... evaluate), so the
    # problems of one stage sit together even though they come from two validation passes.
    def key(item: tuple[Loc, str]) -> int:
        top = item[0][0] if item[0] else ""
        return _TOP_ORDER.index(top) if top in _TOP_ORDER else len(_TOP_ORDER)

    return [f"{_path(loc) or '<manifest>'}: {msg}" for loc, msg in sorted(problems, key=key)]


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

