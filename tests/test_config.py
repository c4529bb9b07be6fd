"""config/schema.yaml and ddsim.config: the default config validates, mistakes name their key."""
import copy
import json
from pathlib import Path

import pytest
import yaml

from ddsim.config import ConfigError, experiments, fit_config, load_config, models, rig_spec

DEFAULT = Path(__file__).resolve().parent.parent / "config" / "config.yaml"


@pytest.fixture
def raw():
    return yaml.safe_load(DEFAULT.read_text())


def first_virtual(cfg):
    return next(name for name, spec in cfg["specimens"].items() if "world" in spec)


def write_bundles(folder, roles):
    for name, role in roles.items():
        (folder / name).mkdir(parents=True)
        (folder / name / "bundle.json").write_text(json.dumps({"experiment": {"name": name, "role": role}}))


def test_default_config_validates():
    cfg = load_config(DEFAULT)
    assert cfg["specimens"]
    for name in cfg["specimens"]:
        assert any(e["role"] == "fit" for e in experiments(cfg, name).values())
        assert models(cfg, name)


@pytest.mark.parametrize(
    "mistake, expected",
    [
        (lambda c, s: c.update(colour="red"), r"^config: .*'colour' was unexpected"),
        (lambda c, s: c["specimens"][s]["world"].update(nosie={}), r"^config: specimens\.{s}\.world: .*'nosie'"),
        (lambda c, s: c["specimens"][s]["world"]["noise"].update(position_m=-1),
         r"^config: specimens\.{s}\.world\.noise\.position_m: -1 is less than the minimum of 0"),
        (lambda c, s: c["specimens"][s].update(measured="data/mine"),
         r"^config: specimens\.{s}: needs exactly one of: world: .* \| measured: "),
        (lambda c, s: c["specimens"][s].pop("world"), r"^config: specimens\.{s}: needs exactly one of"),
        (lambda c, s: c["specimens"][s]["world"]["effects"].append({"cause": "gremlins"}),
         r"^config: specimens\.{s}\.world\.effects\.0\.cause: 'gremlins' is not one of"),
        (lambda c, s: c["specimens"][s]["world"].update(truth={"synthetic": "stvk", "k_uu": "stiff"}),
         r"^config: specimens\.{s}\.world\.truth\.k_uu: 'stiff' is not of type 'number'"),
        (lambda c, s: c["specimens"][s]["world"].update(divisions=3),
         r"^config: specimens\.{s}\.world\.divisions: 3 is less than the minimum of 4"),
        (lambda c, s: c["fit"]["posterior"].update(walkers="many"), r"^config: fit\.posterior\.walkers: 'many'"),
        (lambda c, s: c["specimens"].update({"my specimen": c["specimens"][s]}), r"^config: specimens: 'my specimen'"),
    ],
    ids=["top-level key", "nested key", "negative noise", "world and measured", "neither",
         "unknown effect", "truth override", "divisions", "walkers type", "specimen name"],
)
def test_mistakes_name_their_key(raw, mistake, expected):
    s = first_virtual(raw)
    mistake(raw, s)
    with pytest.raises(ConfigError, match=expected.replace("{s}", s)):
        load_config(raw)


def test_defaults_are_filled_and_input_kept(raw):
    minimal = {"specimens": {"a": {"kind": "cloth", "world": {"truth": "gray-interlock"}},
                             "b": {"kind": "cloth", "world": {"truth": {"synthetic": "stvk_nonlinear"}}}}}
    before = copy.deepcopy(minimal)
    cfg = load_config(minimal)
    assert minimal == before
    assert cfg["fit"]["posterior"]["walkers"] == raw["fit"]["posterior"]["walkers"]
    assert cfg["models"] == raw["models"]
    a, b = cfg["specimens"]["a"]["world"], cfg["specimens"]["b"]["world"]
    assert a["noise"] == raw["specimens"][first_virtual(raw)]["world"]["noise"]
    assert a["effects"] == [] and a["effects"] is not b["effects"]


def test_paths_are_relative_to_the_config_file(tmp_path):
    write_bundles(tmp_path / "data" / "mine", {"pull": "fit"})
    path = tmp_path / "my.yaml"
    path.write_text(yaml.safe_dump({"specimens": {
        "mine": {"kind": "cloth", "measured": "data/mine"},
        "table": {"kind": "cloth", "world": {"truth": "tables/silk.json"}},
        "named": {"kind": "cloth", "world": {"truth": "gray-interlock"}},
    }}))
    cfg = load_config(path)
    assert cfg["specimens"]["mine"]["measured"] == str(tmp_path / "data" / "mine")
    assert cfg["specimens"]["table"]["world"]["truth"] == str(tmp_path / "tables" / "silk.json")
    assert cfg["specimens"]["named"]["world"]["truth"] == "gray-interlock"


def test_measured_experiments_take_roles_from_bundles(tmp_path):
    write_bundles(tmp_path, {"pull_a": "fit", "pull_b": "fit", "hold": "validation"})
    cfg = load_config({"specimens": {"mine": {"kind": "cloth", "measured": str(tmp_path)}}})
    assert {e: x["role"] for e, x in experiments(cfg, "mine").items()} == \
        {"hold": "validation", "pull_a": "fit", "pull_b": "fit"}
    assert experiments(cfg, "mine")["hold"]["source"] == str(tmp_path / "hold")

    cfg["specimens"]["mine"]["experiments"] = ["pull_a", "hold"]
    assert list(experiments(cfg, "mine")) == ["pull_a", "hold"]
    cfg["specimens"]["mine"]["experiments"] = ["hold"]
    with pytest.raises(ConfigError, match=r"specimens\.mine: no experiment with role 'fit'"):
        experiments(cfg, "mine")
    cfg["specimens"]["mine"]["experiments"] = ["pull_c"]
    with pytest.raises(ConfigError, match=r"specimens\.mine\.experiments: \['pull_c'\]"):
        experiments(cfg, "mine")


def test_a_bundle_without_role_names_its_file(tmp_path):
    (tmp_path / "pull").mkdir()
    (tmp_path / "pull" / "bundle.json").write_text('{"experiment": {"name": "pull"}}')
    cfg = load_config({"specimens": {"mine": {"kind": "cloth", "measured": str(tmp_path)}}})
    with pytest.raises(ConfigError, match=r"pull/bundle\.json: experiment\.role"):
        experiments(cfg, "mine")


def test_virtual_experiments_can_be_restricted(raw):
    s = first_virtual(raw)
    raw["specimens"][s]["experiments"] = ["shear", "corner_pull_1"]
    assert list(experiments(load_config(raw), s)) == ["shear", "corner_pull_1"]
    raw["specimens"][s]["experiments"] = ["shaer"]
    with pytest.raises(ConfigError, match=rf"specimens\.{s}\.experiments: \['shaer'\] not in cloth_experiments"):
        experiments(load_config(raw), s)


def test_rule_parameters(raw):
    cfg = load_config(raw)
    s = first_virtual(cfg)
    spec = json.loads(rig_spec(cfg, s, "shear"))
    assert spec == {"name": s, "kind": cfg["specimens"][s]["kind"], "world": cfg["specimens"][s]["world"],
                    "experiment": {"name": "shear", **cfg["cloth_experiments"]["shear"]}}
    assert json.loads(fit_config(cfg)) == {**cfg["fit"], "seed": cfg["seed"]}
