"""Manifest loading: overrides, interpolation, and problems reported at their YAML path."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from powerkit.agents.ppo.params import CurationPPOParams, RecurrentPPOParams
from powerkit.config import Params
from powerkit.manifest import (
    STAGE_KINDS,
    Manifest,
    ManifestError,
    Problem,
    ResolvedManifest,
    check_manifest,
    load_manifest,
    manifest_json_schema,
)
from powerkit.registry import load_registry

VALID = """\
name: tiny-cartpole
seed: 3
env:
  plugin: gymnax
  params: {env_id: CartPole-v1}
dataset:
  plugin: curated
  params: {transitions: 2000, checkpoints: 4}
world_model:
  plugin: mlp
  params: {max_steps: 20}
  ensemble: {members: 3}
sampler:
  plugin: dr
agent:
  plugin: ppo_rnn
  params: {total_timesteps: 1000}
evaluate:
  plugin: real_env
  params: {episodes: 5}
"""


@pytest.fixture(scope="module")
def registry():
    return load_registry()


@pytest.fixture
def write(tmp_path):
    """Write a manifest, optionally replacing one line of VALID, and return its path."""

    def _write(text: str = VALID, name: str = "m.yaml", **replace: str):
        for old, new in replace.items():
            assert old in text
            text = text.replace(old, new)
        path = tmp_path / name
        path.write_text(text)
        return path

    return _write


def problems_of(path, registry, overrides=()):
    with pytest.raises(ManifestError) as err:
        load_manifest(path, overrides, registry=registry)
    return err.value.problems


def records_of(path, registry, overrides=()):
    with pytest.raises(ManifestError) as err:
        load_manifest(path, overrides, registry=registry)
    return err.value.records


def pos(path, needle: str, nth: int = 1) -> tuple[int, int]:
    """1-based (line, column) of the nth occurrence of ``needle`` in the file."""
    text = Path(path).read_text()
    at = -1
    for _ in range(nth):
        at = text.index(needle, at + 1)
    line = text.count("\n", 0, at) + 1
    return line, at - (text.rfind("\n", 0, at) + 1) + 1


def where(problem: Problem) -> tuple[int | None, int | None]:
    return problem.line, problem.column


def r(old: str, new: str) -> dict[str, str]:
    return {old: new}


def test_valid_manifest_loads_with_typed_params(write, registry):
    resolved = load_manifest(write(), registry=registry)
    assert isinstance(resolved, ResolvedManifest)
    assert resolved.manifest.name == "tiny-cartpole" and resolved.manifest.seed == 3
    assert resolved.manifest.world_model.ensemble.members == 3
    assert resolved.manifest.world_model.ensemble.holdout == 0
    agent = resolved.params_of("agent")
    assert isinstance(agent, RecurrentPPOParams)
    assert agent.total_timesteps == 1000 and agent.lr == RecurrentPPOParams().lr
    assert isinstance(resolved.params_of("dataset").ppo, CurationPPOParams)
    assert resolved.params_of("sampler").model_dump() == {}
    assert set(resolved.components) == set(STAGE_KINDS)
    assert resolved.components["world_model"].name == "mlp"
    assert resolved.source is not None and resolved.source.name == "m.yaml"


def test_unknown_field_suggests_the_close_name(write, registry):
    path = write(**r("{total_timesteps: 1000}", "{total_timesteps: 1000, lrr: 0.1}"))
    assert problems_of(path, registry) == ["agent.params.lrr: unknown field (did you mean 'lr'?)"]
    # Positioned at the unknown key itself: line 17, column 35 of the file.
    [problem] = records_of(path, registry)
    assert (problem.file, problem.line, problem.column) == (str(path), 17, 35) == (str(path), *pos(path, "lrr"))
    assert (problem.path, problem.severity, problem.override) == ("agent.params.lrr", "error", None)
    assert problem.format_text() == f"{path}:17:35: agent.params.lrr: unknown field (did you mean 'lr'?)"


def test_unknown_field_without_a_close_name_has_no_hint(write, registry):
    path = write(**r("{total_timesteps: 1000}", "{total_timesteps: 1000, zzzzzz: 1}"))
    assert problems_of(path, registry) == ["agent.params.zzzzzz: unknown field"]


def test_unknown_field_deep_in_nested_params(write, registry):
    path = write(**r("checkpoints: 4}", "checkpoints: 4, ppo: {gama: 0.9}}"))
    assert problems_of(path, registry) == [
        "dataset.params.ppo.gama: unknown field (did you mean 'gamma'?)"
    ]
    [problem] = records_of(path, registry)
    assert where(problem) == pos(path, "gama")


def test_wrong_type_keeps_pydantic_message(write, registry):
    path = write(**r("{total_timesteps: 1000}", "{total_timesteps: 1000, lr: fast}"))
    [problem] = problems_of(path, registry)
    assert problem.startswith("agent.params.lr: Input should be a valid number")
    assert "'fast'" in problem
    # A bad value is positioned at the value (where the fix goes), not at its key.
    [record] = records_of(path, registry)
    assert where(record) == pos(path, "fast") == (17, 39)
    assert record.message.startswith("Input should be a valid number") and record.path == "agent.params.lr"


def test_list_items_are_addressed_by_index(write, registry):
    path = write(**r("{max_steps: 20}", "{max_steps: 20, hidden_sizes: [64, wide]}"))
    [problem] = problems_of(path, registry)
    assert problem.startswith("world_model.params.hidden_sizes[1]: Input should be a valid integer")
    assert where(records_of(path, registry)[0]) == pos(path, "wide")


def test_missing_stage(write, registry):
    text = VALID.replace("dataset:\n  plugin: curated\n  params: {transitions: 2000, checkpoints: 4}\n", "")
    # The POWER agent learns from a dataset: the section it needs is named, with an example.
    assert problems_of(write(text), registry) == [
        "dataset: agent 'ppo_rnn' learns from a dataset and needs a dataset section: e.g. {plugin: curated}"]


def test_stage_that_is_not_a_mapping(write, registry):
    assert problems_of(write(**r("  plugin: dr\n", "  - dr\n")), registry) == [
        "sampler: expected a mapping like {plugin: NAME, params: {...}} (got ['dr'])"
    ]


def test_missing_plugin_key(write, registry):
    path = write(**r("  plugin: dr\n", "  params: {}\n"))
    assert problems_of(path, registry) == ["sampler.plugin: field required"]
    # A missing key has no node: the position is the mapping that lacks it (sampler's, line 14).
    [problem] = records_of(path, registry)
    assert where(problem) == (14, 3) == pos(path, "params: {}")
    # A missing section: the top-level mapping lacks it.
    text = VALID.replace("sampler:\n  plugin: dr\n", "")
    [problem] = records_of(write("# a comment first\n" + text, name="nosampler.yaml"), registry)
    assert problem.path == "sampler" and where(problem) == (2, 1)


def test_unknown_plugin_lists_the_available_ones(write, registry):
    path = write(**r("plugin: dr", "plugin: plr_v9"))
    available = ", ".join(registry.names("sampler"))
    assert problems_of(path, registry) == [f"sampler.plugin: unknown sampler 'plr_v9' (available: {available})"]


def test_unknown_top_level_key(write, registry):
    path = write(**r("seed: 3\n", "seed: 3\nsede: 4\n"))
    assert problems_of(path, registry) == ["sede: unknown field (did you mean 'seed'?)"]


def test_ensemble_fields_are_checked(write, registry):
    path = write(**r("{members: 3}", "{members: 0, holdot: 1}"))
    assert problems_of(path, registry) == [
        "world_model.ensemble.members: Input should be greater than or equal to 1 (got 0)",
        "world_model.ensemble.holdot: unknown field (did you mean 'holdout'?)",
    ]
    path = write(**r("{members: 3}", "{members: 3, holdout: -1}"))
    assert problems_of(path, registry) == [
        "world_model.ensemble.holdout: Input should be greater than or equal to 0 (got -1)"
    ]


def test_bad_name_is_reported(write, registry):
    [problem] = problems_of(write(**r("name: tiny-cartpole", "name: tiny cartpole")), registry)
    assert problem.startswith("name: String should match pattern")


@pytest.mark.parametrize("name, why", [
    (".", "runs/./ is runs/ itself"),
    ("..", "runs/../ is the folder above runs/"),
    (".cache", ("names starting with '.' are kept for powerkit's own folders under runs/ "
                "(runs/.cache is the stage cache)")),
    (".hidden", "names starting with '.' are kept"),
])
def test_a_name_that_leaves_runs_or_takes_a_powerkit_folder_is_refused(write, registry, name, why):
    path = write(**r("name: tiny-cartpole", f"name: '{name}'"))
    [problem] = records_of(path, registry)
    assert problem.path == "name" and where(problem) == (1, 7)
    assert problem.message.startswith(f"{name!r} cannot name a run directory: {why}")
    assert problem.message.endswith("start the name with a letter, a digit, '_' or '-'")
    # The same from an override, which names the override instead of a line.
    [problem] = records_of(write(), registry, [f"name={name}"])
    assert problem.override == f"name={name}" and where(problem) == (None, None)


@pytest.mark.parametrize("name", ["a.b", "_x", "-x", "v1.2", "x..y"])
def test_names_with_dots_inside_are_still_fine(write, registry, name):
    assert load_manifest(write(**r("name: tiny-cartpole", f"name: '{name}'")), registry=registry).manifest.name == name


def test_several_problems_are_reported_at_once_in_manifest_order(write, registry):
    path = write(**{
        "seed: 3\n": "seed: many\n",
        "plugin: dr": "plugin: plr_v9",
        "{total_timesteps: 1000}": "{total_timesteps: 1000, lrr: 0.1}",
        "{episodes: 5}": "{episodes: 0}",
    })
    problems = problems_of(path, registry)
    assert [p.split(":")[0] for p in problems] == [
        "seed", "sampler.plugin", "agent.params.lrr", "evaluate.params.episodes"
    ]
    assert str(ManifestError(problems)) == "\n".join(problems)


def test_empty_params_mean_defaults(write, registry):
    resolved = load_manifest(write(**r("  params: {episodes: 5}\n", "  params:\n")), registry=registry)
    assert resolved.params_of("evaluate").episodes == 50


def test_interpolation_is_resolved(write, registry):
    path = write(**r("{episodes: 5}", "{episodes: '${dataset.params.checkpoints}'}"))
    resolved = load_manifest(path, registry=registry)
    assert resolved.params_of("evaluate").episodes == 4
    assert resolved.data["evaluate"]["params"]["episodes"] == 4


def test_broken_interpolation_names_the_path(write, registry):
    path = write(**r("{episodes: 5}", "{episodes: '${dataset.params.chekpoints}'}"))
    [problem] = problems_of(path, registry)
    assert problem.startswith(
        "evaluate.params.episodes: cannot resolve interpolation ${dataset.params.chekpoints}: "
    )
    assert "chekpoints" in problem.split(": ", 2)[2]
    # Positioned at the value holding the ${...} (its quote), line 20.
    [record] = records_of(path, registry)
    assert where(record) == pos(path, "'${") and record.line == 20


def test_a_problem_with_an_interpolated_value_names_the_line_of_the_interpolation(write, registry):
    path = write(**r("{episodes: 5}", "\n    episodes: '${name}'"))
    [record] = records_of(path, registry)
    assert record.path == "evaluate.params.episodes" and where(record) == (21, 15) == pos(path, "'${name}'")
    # The file shows the interpolation, the message its value: it names both.
    assert record.message.startswith("Input should be a valid integer")
    assert "(got 'tiny-cartpole')" in record.message and record.message.endswith("(from ${name})")


def test_missing_value_marker_is_reported(write, registry):
    path = write(**r("{episodes: 5}", "\n    episodes: ???"))
    [problem] = problems_of(path, registry)
    assert problem == "evaluate.params.episodes: missing value (???)"
    assert where(records_of(path, registry)[0]) == pos(path, "???")


def test_overrides_are_applied_and_typed(write, registry):
    resolved = load_manifest(
        write(), ["agent.params.lr=1e-3", "seed=7", "world_model.ensemble.members=5"],
        registry=registry,
    )
    assert resolved.params_of("agent").lr == pytest.approx(1e-3)
    assert isinstance(resolved.data["agent"]["params"]["lr"], float)
    assert resolved.manifest.seed == 7
    assert resolved.manifest.world_model.ensemble.members == 5


def test_a_list_item_is_overridden_by_the_path_problems_print(write, registry):
    path = write(**r("{max_steps: 20}", "{max_steps: 20, hidden_sizes: [32, 32]}"))
    resolved = load_manifest(path, ["world_model.params.hidden_sizes[0]=64"], registry=registry)
    assert resolved.data["world_model"]["params"]["hidden_sizes"] == [64, 32]
    assert problems_of(path, registry, ["world_model.params.hidden_sizes[9]=64"]) == [
        "override 'world_model.params.hidden_sizes[9]=64': list index out of range"
    ]


def test_switching_plugins_by_override_names_the_old_plugins_params(write, registry, tmp_path):
    data = tmp_path / "data.npz"
    data.write_bytes(b"")  # validation checks that the file exists; loading it is the run's job
    switch = ["dataset.plugin=file", f"dataset.params.path={data}"]
    problems = problems_of(write(), registry, switch)
    assert problems == [
        f"dataset.params.{key}: unknown field: a param of dataset plugin 'curated', not of 'file' "
        "(if it is left over from switching plugins, clear the old params with dataset.params=null)"
        for key in ("transitions", "checkpoints")
    ]
    # ...and the way out it names works (a typo is still a typo).
    resolved = load_manifest(write(), ["dataset.params=null", *switch], registry=registry)
    assert resolved.data["dataset"] == {"plugin": "file", "params": {"path": str(data)}}
    # A missing file is a validation problem already, not a surprise when the run starts.
    [missing] = problems_of(write(), registry, ["dataset.params=null", "dataset.plugin=file",
                                                 f"dataset.params.path={tmp_path / 'absent.npz'}"])
    assert missing.startswith(f"dataset.params.path: {tmp_path / 'absent.npz'}: no such file (make a dataset file")
    assert problems_of(write(), registry, ["dataset.params.transitons=5"]) == [
        "dataset.params.transitons: unknown field (did you mean 'transitions'?)"
    ]


def test_overrides_feed_interpolations(write, registry):
    path = write(**r("{episodes: 5}", "{episodes: '${dataset.params.checkpoints}'}"))
    resolved = load_manifest(path, ["dataset.params.checkpoints=9"], registry=registry)
    assert resolved.params_of("evaluate").episodes == 9


def test_bad_override_is_named(write, registry):
    path = write()
    problems = problems_of(path, registry, ["agent.params.lr", "seed=[1,"])
    assert problems[0].startswith("override 'agent.params.lr': expected KEY=VALUE")
    assert problems[1].startswith("override 'seed=[1,': cannot parse the value")
    first = records_of(path, registry, ["agent.params.lr", "seed=[1,"])[0]
    assert (first.file, first.line, first.path, first.override) == (str(path), None, "", "agent.params.lr")
    assert first.format_text().startswith(f"{path}: override 'agent.params.lr': expected KEY=VALUE")


def test_override_typo_is_an_unknown_field(write, registry):
    assert problems_of(write(), registry, ["agent.params.lrr=1e-3"]) == [
        "agent.params.lrr: unknown field (did you mean 'lr'?)"
    ]


def test_a_problem_an_override_caused_names_the_override_instead_of_a_line(write, registry):
    path = write(**r("{total_timesteps: 1000}", "{total_timesteps: 1000, lr: 0.1}"))
    overrides = ["agent.params.lrr=1e-3", "agent.params.lr=-1", "agent.params={gamma: 2}", "seed=4"]
    records = records_of(path, registry, overrides)
    assert [(p.path, p.override, p.line, p.column) for p in records] == [
        ("agent.params.lr", "agent.params.lr=-1", None, None),  # in the file too, but replaced
        ("agent.params.gamma", "agent.params={gamma: 2}", None, None),  # a mapping merged in
        ("agent.params.lrr", "agent.params.lrr=1e-3", None, None),
    ]
    assert records[0].format_text() == (
        f"{path}: agent.params.lr: Input should be greater than 0 (got -1) (override agent.params.lr=-1)")
    # The legacy lines stay position-free and label-free.
    assert records[2].text == "agent.params.lrr: unknown field (did you mean 'lr'?)"
    # A merged mapping sets only its own keys: a problem elsewhere in it keeps its line.
    [problem] = records_of(path, registry, ["agent.params={lr: 0.01}", "agent.params.total_timesteps=x"])
    assert problem.override == "agent.params.total_timesteps=x"
    typo = write(**r("{total_timesteps: 1000}", "{total_timesteps: x}"), name="t.yaml")
    [problem] = records_of(typo, registry, ["agent.params={lr: 0.01}"])
    assert problem.override is None and where(problem) == pos(typo, "x}") == (17, 29)


def test_missing_file(tmp_path, registry):
    path = tmp_path / "nope.yaml"
    assert problems_of(path, registry) == [f"{path}: no such manifest file"]
    assert problems_of(tmp_path, registry) == [
        f"{tmp_path}: is a directory; give a manifest file (e.g. {tmp_path}/manifest.yaml)"
    ]
    # A bare word is most likely an override missing its '=': say so.
    assert problems_of(Path("lr"), registry) == [
        "lr: no such manifest file (an override needs KEY=VALUE, e.g. agent.params.lr=1e-3)"
    ]


def test_yaml_syntax_error_names_file_and_line(write, registry):
    path = write("name: x\nenv: {plugin: gymnax\nseed: 1\n")
    [problem] = problems_of(path, registry)
    assert problem.startswith(f"{path}: line 3")
    assert "YAML syntax error" in problem
    [record] = records_of(path, registry)
    assert (record.line, record.column, record.path) == (3, 5, "")
    assert record.format_text().startswith(f"{path}:3:5: YAML syntax error: ")


def test_duplicate_key_is_a_yaml_error(write, registry):
    [problem] = problems_of(write("name: a\nname: b\n"), registry)
    assert "duplicate key" in problem and "line 2" in problem


def test_top_level_must_be_a_mapping(write, registry):
    [problem] = problems_of(write("- a\n- b\n"), registry)
    assert problem.endswith("a manifest must be a mapping of keys to values, got a list")


def test_to_yaml_round_trips(write, registry):
    path = write(**r("{episodes: 5}", "{episodes: '${dataset.params.checkpoints}'}"))
    resolved = load_manifest(path, ["agent.params.lr=1e-3"], registry=registry)
    text = resolved.to_yaml()
    assert "${" not in text  # saved resolved: a run directory must not depend on its source
    assert OmegaConf.to_container(OmegaConf.create(text)) == resolved.data
    again = write(text, name="again.yaml")
    assert load_manifest(again, registry=registry).data == resolved.data


def test_json_schema_constrains_params_per_plugin(registry):
    schema = manifest_json_schema(registry)
    assert schema["$schema"].endswith("2020-12/schema")
    assert set(Manifest.model_fields) <= set(schema["properties"])
    assert schema["additionalProperties"] is False
    defs = schema["$defs"]
    for stage, kind in STAGE_KINDS.items():
        stage_schema = schema["properties"][stage]
        assert stage_schema["properties"]["plugin"]["enum"] == registry.names(kind)
        branches = {b["if"]["properties"]["plugin"]["const"]: b["then"] for b in stage_schema["allOf"]}
        assert set(branches) == set(registry.names(kind))
        for then in branches.values():
            ref = then["properties"]["params"]["$ref"]
            assert ref.startswith("#/$defs/") and ref.removeprefix("#/$defs/") in defs
    agent = schema["properties"]["agent"]["allOf"][0]["then"]["properties"]["params"]["$ref"]
    agent_def = defs[agent.removeprefix("#/$defs/")]
    assert agent_def["additionalProperties"] is False and "lr" in agent_def["properties"]
    # A nested model is shared through $defs, and every $ref points at an existing def.
    refs: list[str] = []

    def collect(node):
        if isinstance(node, dict):
            refs.extend(v for k, v in node.items() if k == "$ref")
            for v in node.values():
                collect(v)
        elif isinstance(node, list):
            for v in node:
                collect(v)

    collect(schema)
    assert refs and all(ref.removeprefix("#/$defs/") in defs for ref in refs)
    assert "ensemble" in schema["properties"]["world_model"]["properties"]
    # `dataset: file` has a required `path`, so its params must be present.
    file_then = next(b["then"] for b in schema["properties"]["dataset"]["allOf"]
                     if b["if"]["properties"]["plugin"]["const"] == "file")
    assert file_then["required"] == ["params"]


def test_early_stopping_without_holdout_members_is_an_error():
    tiny = Path(__file__).parents[1] / "experiments" / "tiny" / "cartpole.yaml"
    with pytest.raises(ManifestError) as err:
        load_manifest(tiny, overrides=["agent.early_stopping.patience=2"])
    assert err.value.problems == ["agent.early_stopping: needs hold-out members: set world_model.ensemble.holdout > 0"]
    ok = load_manifest(tiny, overrides=["agent.early_stopping.patience=2", "world_model.ensemble.holdout=2"])
    assert ok.manifest.agent.early_stopping.patience == 2 and ok.manifest.world_model.ensemble.holdout == 2


def test_json_schema_accepts_what_validate_accepts_and_rejects_a_typo(registry):
    import jsonschema

    validator = jsonschema.Draft202012Validator(manifest_json_schema(registry))
    validator.check_schema(validator.schema)
    data = OmegaConf.to_container(OmegaConf.create(VALID))
    data["evaluate"]["params"]["episodes"] = "${dataset.params.checkpoints}"  # docs' own example
    data["agent"]["params"]["lr"] = "???"
    assert list(validator.iter_errors(data)) == []
    data["world_model"]["params"]["epocs"] = 1
    data["evaluate"]["params"]["episodes"] = "five"  # neither an integer nor an interpolation
    errors = sorted(".".join(map(str, e.absolute_path)) for e in validator.iter_errors(data))
    assert errors == ["evaluate.params.episodes", "world_model.params"], errors


# --- optional sections, checked against what the agent requires ---------------------------

WORLD_MODEL_SECTION = "world_model:\n  plugin: mlp\n  params: {max_steps: 20}\n  ensemble: {members: 3}\n"
SAMPLER_SECTION = "sampler:\n  plugin: dr\n"


def test_an_agent_training_in_world_models_needs_a_world_model_section(write, registry):
    assert registry.get("agent", "ppo_rnn").requires == {"dataset", "world_models", "sampler"}
    path = write(**r(WORLD_MODEL_SECTION, ""))
    assert problems_of(path, registry) == [
        "world_model: agent 'ppo_rnn' trains in world models and needs a world_model section: "
        "an ensemble to train in, e.g. {plugin: mlp}"
    ]
    # Without both, each section is named, in manifest order.
    both = write(VALID.replace(WORLD_MODEL_SECTION, "").replace(SAMPLER_SECTION, ""))
    assert [p.split(":")[0] for p in problems_of(both, registry)] == ["world_model", "sampler"]


def test_a_valid_manifest_has_no_warnings_and_its_agents_requires(write, registry):
    resolved = load_manifest(write(), registry=registry)
    assert resolved.warnings == ()
    assert resolved.requires == {"dataset", "world_models", "sampler"}


class _OfflineParams(Params):
    total_timesteps: int = 1


@pytest.fixture
def offline_registry():
    """The built-ins plus an agent that needs only the dataset (as behaviour cloning does)."""
    reg = load_registry()
    with reg.attribute_to("test-dist"):
        reg.add("agent", "offline", params=_OfflineParams, factory="x:y", requires={"dataset"})
    return reg


def test_a_section_the_agent_does_not_use_is_a_warning_not_a_problem(write, offline_registry):
    path = write(**r("plugin: ppo_rnn", "plugin: offline"))
    resolved = load_manifest(path, registry=offline_registry)
    assert resolved.requires == {"dataset"}
    assert resolved.manifest.world_model is not None  # kept as written; the run ignores it
    assert resolved.warnings == (
        "world_model: agent 'offline' does not use world models (it requires: dataset); the section is ignored",
        "sampler: agent 'offline' does not use sampler (it requires: dataset); the section is ignored",
    )
    # Structured too: severity warning, at the section's key.
    assert [(w.severity, w.path, w.line, w.column) for w in resolved.warning_records] == [
        ("warning", "world_model", 9, 1), ("warning", "sampler", 13, 1)]
    assert resolved.warning_records[1].format_text() == f"{path}:13:1: warning: {resolved.warnings[1]}"
    check = check_manifest(path, registry=offline_registry)
    assert check.errors == [] and check.warnings == list(resolved.warning_records)
    # Beside an error, the warnings are still reported (but are not among `problems`).
    with pytest.raises(ManifestError) as err:
        load_manifest(path, ["agent.params.total_timesteps=x"], registry=offline_registry)
    assert [p.severity for p in err.value.records] == ["error", "warning", "warning"]
    assert len(err.value.problems) == 1
    # Without those sections the same agent validates cleanly: they are optional.
    bare = write(VALID.replace("plugin: ppo_rnn", "plugin: offline")
                 .replace(WORLD_MODEL_SECTION, "").replace(SAMPLER_SECTION, ""), name="bare.yaml")
    resolved = load_manifest(bare, registry=offline_registry)
    assert resolved.warnings == ()
    assert resolved.manifest.world_model is None and resolved.manifest.sampler is None
    assert set(resolved.components) == set(STAGE_KINDS) - {"world_model", "sampler"}


def test_json_schema_does_not_require_the_optional_sections(registry):
    schema = manifest_json_schema(registry)
    assert {"dataset", "world_model", "sampler"} <= set(schema["properties"])
    assert not {"dataset", "world_model", "sampler"} & set(schema.get("required", []))
    assert {"env", "agent", "evaluate"} <= set(schema["required"])


def test_known_reward_needs_a_reward_term_for_the_env(write, registry):
    """CartPole has no known reward term: ``world_model.known_reward`` on it names the env
    and the terms there are; Brax's halfcheetah has one."""
    (problem,) = problems_of(write(), registry, ["world_model.known_reward=true"])
    assert "world_model.known_reward" in problem and "'CartPole-v1' has no known reward term" in problem
    assert "halfcheetah" in problem
    resolved = load_manifest(Path(__file__).parents[1] / "experiments/tiny/cheetah_visual.yaml", ["world_model.known_reward=true"],
                             registry=registry)
    assert resolved.manifest.world_model.known_reward
