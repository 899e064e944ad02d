"""`gdnmpc-gen schema`: the JSON Schema accepts every shipped spec, rejects what the loader
rejects for type errors and unknown keys, and covers exactly the loader's key table.

The schema is checked with the `jsonschema` package (a test dependency only); the
independent reference for every mutation is the loader itself, which must reject it too
and name the same key."""

from __future__ import annotations

import copy
import re

import pytest
import yaml
from click.testing import CliRunner

jsonschema = pytest.importorskip("jsonschema")

from gdnmpc_gen import cli, schema, settings, spec  # noqa: E402
from gdnmpc_gen.errors import SpecError  # noqa: E402

from conftest import SPECS_DIR, SPEC_FILES  # noqa: E402

BASE = SPECS_DIR / "damped_pendulum.yaml"


@pytest.fixture(scope="module")
def validator():
    doc = schema.schema()
    jsonschema.Draft202012Validator.check_schema(doc)
    return jsonschema.Draft202012Validator(doc)


def runner() -> CliRunner:
    try:
        return CliRunner(mix_stderr=False)
    except TypeError:
        return CliRunner()


def errors(validator, data) -> list:
    return sorted(validator.iter_errors(data), key=lambda e: list(e.absolute_path))


def test_schema_is_draft_2020_12_and_deterministic():
    doc = schema.schema()
    assert doc["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema.text() == schema.text()
    assert doc["required"] == ["name", "states", "inputs", "dynamics", "cost", "expansion",
                               "series", "controller"]
    assert doc["properties"]["expansion"]["properties"]["order"]["maximum"] == 12
    assert doc["properties"]["series"]["properties"]["order"]["maximum"] == 40


@pytest.mark.parametrize("path", SPEC_FILES, ids=[p.stem for p in SPEC_FILES])
def test_every_shipped_spec_validates(validator, path):
    data = yaml.safe_load(path.read_text())
    assert errors(validator, data) == []


DATA_SPECS = sorted((SPECS_DIR.parent / "tests" / "data").glob("*.yaml"))


@pytest.mark.parametrize("path", DATA_SPECS, ids=[p.stem for p in DATA_SPECS])
def test_test_data_specs_with_definitions_validate(validator, path):
    spec.load_spec(path)
    assert errors(validator, yaml.safe_load(path.read_text())) == []


def test_docs_example_and_starter_validate(validator):
    doc = (SPECS_DIR.parent / "docs" / "spec-format.md").read_text()
    blocks = re.findall(r"```yaml\n(.*?)```", doc, re.S)
    assert len(blocks) >= 1
    for block in blocks:
        data = yaml.safe_load(block)
        spec.load_spec_text(block, "spec-format.md")      # the loader agrees
        assert errors(validator, data) == [], block[:60]
    starter = cli.STARTER.format(name="plant", file="plant.yaml", modeline=schema.modeline())
    assert errors(validator, yaml.safe_load(starter)) == []


def _set(data: dict, path: tuple, value) -> None:
    d = data
    for p in path[:-1]:
        d = d[p]
    if value is DELETE:
        del d[path[-1]]
    else:
        d[path[-1]] = value


DELETE = object()

# (path, value, the key path the loader's error names, the schema error's instance path)
MUTATIONS = [
    (("cots",), {"Q": [1]}, "cots", ()),
    (("cost", "RR"), [1], "cost.RR", ("cost",)),
    (("controller", "step"), 1, "controller.step", ("controller",)),
    (("validation", "tolerances"), {"seris": 1.0}, "validation.tolerances.seris",
     ("validation", "tolerances")),
    (("states",), "theta", "states", ("states",)),
    (("states",), ["theta", 3], "states[1]", ("states", 1)),
    (("states",), ["theta", "int"], "states[1]", ("states", 1)),
    (("states",), ["theta", "lambda"], "states[1]", ("states", 1)),
    (("states",), ["theta", "2w"], "states[1]", ("states", 1)),
    (("inputs",), [], "inputs", ("inputs",)),
    (("name",), "Demo", "name", ("name",)),
    (("name",), 7, "name", ("name",)),
    (("parameters", "t"), 1.0, "parameters.t", ("parameters",)),
    (("parameters", "m"), [1.0], "parameters.m", ("parameters", "m")),
    (("expansion", "order"), "three", "expansion.order", ("expansion", "order")),
    (("expansion", "order"), 3.5, "expansion.order", ("expansion", "order")),
    (("expansion", "order"), 13, "expansion.order", ("expansion", "order")),
    (("series", "order"), 0, "series.order", ("series", "order")),
    (("series", "order"), True, "series.order", ("series", "order")),
    (("controller", "sample_time"), [0.01], "controller.sample_time",
     ("controller", "sample_time")),
    (("controller", "sample_time"), -1, "controller.sample_time",
     ("controller", "sample_time")),
    (("controller", "step_size"), 0, "controller.step_size", ("controller", "step_size")),
    (("controller", "algorithm"), "gradient", "controller.algorithm",
     ("controller", "algorithm")),
    (("controller", "max_iterations"), 0, "controller.max_iterations",
     ("controller", "max_iterations")),
    (("cost", "Q"), {"a": 1}, "cost.Q", ("cost", "Q")),
    (("cost", "R"), "1", "cost.R", ("cost", "R")),
    (("dynamics", "f", 1), "__import__('os').system('x')", "dynamics.f[1]",
     ("dynamics", "f", 1)),
    (("dynamics", "f", 1), None, "dynamics.f[1]", ("dynamics", "f", 1)),
    (("dynamics", "F"), ["omega", "0"], "dynamics", ("dynamics",)),
    (("dynamics", "f"), DELETE, "dynamics", ("dynamics",)),
    (("controller", "step_size"), DELETE, "controller.step_size", ("controller",)),
    (("name",), DELETE, "name", ()),
    (("definitions",), ["k1"], "definitions", ("definitions",)),
    (("definitions",), {"int": "2*m"}, "definitions.int", ("definitions",)),
    (("definitions",), {"k1": [1, 2]}, "definitions.k1", ("definitions", "k1")),
    (("definitions",), {"t": "2*m"}, "definitions.t", ("definitions",)),
    (("definitions",), {f"c{i}": i for i in range(201)}, "definitions", ("definitions",)),
    (("definitions",), {"k1": "m; import os"}, "definitions.k1", ("definitions", "k1")),
    (("validation", "samples"), 0, "validation.samples", ("validation", "samples")),
    (("validation", "radius"), -0.1, "validation.radius", ("validation", "radius")),
    (("validation", "reference"), "0.2*sin(t)", "validation.reference",
     ("validation", "reference")),
    # a settings rule (settings.Rule): a newton-only key under algorithm series
    (("controller", "horizon"), 1.0, "controller.horizon", ("controller", "algorithm")),
]


@pytest.mark.parametrize("path, value, key, where", MUTATIONS,
                         ids=[f"{'.'.join(map(str, m[0]))}={'DELETE' if m[1] is DELETE else repr(m[1])}"[:40]
                              for m in MUTATIONS])   # no address in an id: xdist's workers must agree
def test_schema_rejects_what_the_loader_rejects(validator, path, value, key, where):
    data = yaml.safe_load(BASE.read_text())
    assert errors(validator, data) == []
    bad = copy.deepcopy(data)
    _set(bad, path, value)
    with pytest.raises(SpecError) as info:
        spec.load_spec_text(yaml.safe_dump(bad, sort_keys=False), "bad.yaml")
    assert info.value.key == key
    errs = errors(validator, bad)
    assert errs, "the schema accepted it"
    assert tuple(errs[0].absolute_path) == where, [e.message for e in errs]


INTEGER_KEYS = [k for k in spec.KEYS if k.kind == "integer"]


@pytest.mark.parametrize("key", INTEGER_KEYS, ids=[k.path for k in INTEGER_KEYS])
def test_integer_ranges_agree_with_the_loader(validator, key):
    """lo and hi are accepted and lo-1, hi+1 rejected, by the schema and the loader alike."""
    section, name = key.section, key.name
    for value, ok in ((key.lo, True), (key.hi, True), (key.lo - 1, False), (key.hi + 1, False)):
        data = yaml.safe_load(BASE.read_text())
        data.setdefault(section, {})[name] = value
        if section == "controller" and settings.SETTING[name].algorithms == ("newton",):
            data["controller"]["algorithm"] = "newton"   # a rule the schema states (below)
        if key.path == "controller.intervals":
            # a cross-key rule the schema cannot state: horizon / intervals >= sample_time
            data["controller"]["horizon"] = key.hi * data["controller"]["sample_time"]
        if key.path == "controller.jacobian_order":
            # a cross-key rule the schema cannot state: jacobian_order <= series.order
            data["series"]["order"] = max(data["series"]["order"], key.hi)
        assert (errors(validator, data) == []) is ok, (key.path, value)
        text = yaml.safe_dump(data, sort_keys=False)
        if ok:
            spec.load_spec_text(text, "x.yaml")
        else:
            with pytest.raises(SpecError) as info:
                spec.load_spec_text(text, "x.yaml")
            assert info.value.key == key.path
            assert f"between {key.lo} and {key.hi}" in info.value.reason


def _schema_paths(node: dict, prefix: str = "") -> list[str]:
    out = []
    for name, sub in node.get("properties", {}).items():
        path = f"{prefix}{name}"
        out.append(path)
        out.extend(_schema_paths(sub, path + "."))
    return out


def test_every_table_key_is_in_the_schema_and_no_other():
    doc = schema.schema()
    assert _schema_paths(doc) == [k.path for k in spec.KEYS]
    # the loader's own key lists are the table's
    assert spec.TOP_KEYS == tuple(doc["properties"])
    for sec, names in spec.SECTION_KEYS.items():
        assert names == tuple(doc["properties"][sec]["properties"])
        req = [k.name for k in spec.KEYS if k.section == sec and k.required]
        assert doc["properties"][sec].get("required", []) == req
    defaults = {"controller.tolerance": 1e-3, "controller.max_iterations": 100000,
                "controller.algorithm": "simplified", "validation.samples": 6,
                "validation.seed": 0, "validation.duration": 1.0, "validation.radius": 0.1}
    for path, value in defaults.items():
        sec, name = path.split(".")
        assert doc["properties"][sec]["properties"][name]["default"] == value
    # and they are what the loader uses (a spec without those keys)
    m = spec.load_spec_text((SPECS_DIR / "quadrotor_attitude.yaml").read_text()
                            .replace("  tolerance: 1.0e-3\n", ""), "q.yaml")
    assert m.controller.tolerance == 1e-3


def test_cli_schema_writes_the_schema(tmp_path):
    r = runner().invoke(cli.main, ["schema"])
    assert r.exit_code == 0 and r.stdout == schema.text()
    out = tmp_path / "s.json"
    r = runner().invoke(cli.main, ["schema", "-o", str(out)])
    assert r.exit_code == 0 and out.read_text() == schema.text()


def test_init_points_editors_at_the_schema(tmp_path, validator):
    out = tmp_path / "plant.yaml"
    r = runner().invoke(cli.main, ["init", "plant", "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    text = out.read_text()
    assert text.splitlines()[0] == "# yaml-language-server: $schema=gdnmpc-spec.schema.json"
    written = tmp_path / "gdnmpc-spec.schema.json"
    assert written.read_text() == schema.text()
    assert errors(validator, yaml.safe_load(text)) == []
    # a second spec in the same folder leaves the existing schema alone
    written.write_text("{}\n")
    r = runner().invoke(cli.main, ["init", "rig", "-o", str(tmp_path / "rig.yaml")])
    assert r.exit_code == 0 and written.read_text() == "{}\n"
    url = "https://example.org/gdnmpc-spec.schema.json"
    r = runner().invoke(cli.main, ["init", "arm", "-o", str(tmp_path / "arm.yaml"),
                                   "--schema", url])
    assert r.exit_code == 0
    assert (tmp_path / "arm.yaml").read_text().splitlines()[0] == \
        f"# yaml-language-server: $schema={url}"


def test_verdicts_are_the_same_under_draft_07_semantics(validator):
    """Editors' YAML language server validated with draft-07 semantics until 2026 ($ref
    siblings ignored, $defs resolved as a plain JSON pointer). The schema keeps to
    keywords that mean the same in both drafts: every shipped spec and every mutation gets
    the same verdict, and errors at the same place, from a draft-07 validator."""
    d7 = jsonschema.Draft7Validator(schema.schema())
    instances = [yaml.safe_load(p.read_text()) for p in SPEC_FILES + DATA_SPECS]
    for path, value, _key, _where in MUTATIONS:
        bad = yaml.safe_load(BASE.read_text())
        _set(bad, path, value)
        instances.append(bad)
    assert len(instances) == len(SPEC_FILES) + len(DATA_SPECS) + len(MUTATIONS)
    for inst in instances:
        e12, e7 = errors(validator, inst), errors(d7, inst)
        assert bool(e12) == bool(e7)
        assert [tuple(e.absolute_path) for e in e12] == [tuple(e.absolute_path) for e in e7]


SCHEMA_RULES = [(row.key, rule) for row in settings.CONTROLLER_SETTINGS for rule in row.rules
                if settings.FACTS[rule.fact].schema is not None
                and (rule.when == "given" or settings.FACTS[rule.when].schema is not None)]


def test_the_schema_states_the_rules_it_can():
    """One if/then clause per settings rule whose facts a JSON Schema can say: every
    newton-only key's `requires algorithm newton` among them (tests/test_settings.py checks
    each clause's verdicts)."""
    stated = [(k, r.fact) for k, r in SCHEMA_RULES]
    assert set((k, "newton") for k in settings.NEWTON_SETTINGS) <= set(stated)
    assert len(schema.schema()["allOf"]) == len(SCHEMA_RULES)


def _newton_value(key: str):
    row = settings.SETTING[key]
    return row.choices[-1] if row.kind == "choice" else {"int": row.lo, "positive": 1.0}[row.kind]


@pytest.mark.parametrize("key", settings.NEWTON_SETTINGS)
def test_newton_keys_need_algorithm_newton_in_schema_and_loader(validator, key):
    """Under algorithm series the key is refused by both, naming the key (the loader) and
    the algorithm (the schema); under newton both accept it."""
    data = yaml.safe_load(BASE.read_text())
    data["controller"][key] = _newton_value(key)
    with pytest.raises(SpecError) as info:
        spec.load_spec_text(yaml.safe_dump(data, sort_keys=False), "bad.yaml")
    assert info.value.key == f"controller.{key}" and info.value.file == "bad.yaml"
    assert "read by algorithm newton only (algorithm is series)" in info.value.reason
    assert [tuple(e.absolute_path) for e in errors(validator, data)] == [("controller", "algorithm")]
    data["controller"]["algorithm"] = "newton"
    spec.load_spec_text(yaml.safe_dump(data, sort_keys=False), "ok.yaml")
    assert errors(validator, data) == []


def test_multiple_shooting_with_constraints_is_taken_by_schema_and_loader(validator):
    data = yaml.safe_load(BASE.read_text())
    data["controller"].update(algorithm="newton", shooting="multiple")
    spec.load_spec_text(yaml.safe_dump(data, sort_keys=False), "ok.yaml")
    assert errors(validator, data) == []
    data["constraints"] = {"u_min": [-10], "u_max": [10]}
    model = spec.load_spec_text(yaml.safe_dump(data, sort_keys=False), "box.yaml")
    assert model.controller.shooting == "multiple" and model.limits.u_max == (10.0,)
    assert errors(validator, data) == []
