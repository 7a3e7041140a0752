"""Hostile run-folder configs (issue 40): bounded YAML, declared settings, known field classes.

Each crafted ``config.yml`` runs the real ``hnf normals RUN`` in a child process under an
address-space limit (:func:`tests.test_crafted_files.run_limited`): exit 1, one ``error:`` line
naming the problem, no traceback, no output written, no code run. The run folders are built
here from the nerfstudio 1.1.5 ``config.yml`` of ``tests/data/nerfstudio`` with weights of hnf's
own :class:`~hnf_cli.fields.nerfstudio_sdf.NerfstudioSdf` (nerfstudio itself is not needed), and
the unedited folder is read under the same limit (the control). The unit tests of
:mod:`hnf_cli.io.safe_yaml` and :mod:`hnf_cli.interop.config_schema` follow.
"""

from __future__ import annotations

import datetime
import doctest
import math
import os
import re
import shutil
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from hnf_cli.errors import HnfError
from hnf_cli.fields.nerfstudio_sdf import NerfstudioSdf, NerfstudioSdfConfig
from hnf_cli.interop import config_schema, nerfstudio
from hnf_cli.interop.config_schema import REQUIRED, Setting, read_settings, short
from hnf_cli.io import safe_yaml
from hnf_cli.io.safe_yaml import load_plain_yaml, parse_plain_yaml
from tests.conftest import run_cli
from tests.test_crafted_files import run_limited

FIXTURE = Path(__file__).parent / "data" / "nerfstudio" / "neus-facto.config.yml"
SMALL = {"num_layers": 2, "hidden_dim": 16, "geo_feat_dim": 3, "num_levels": 4, "base_res": 4, "max_res": 32,
         "log2_hashmap_size": 8, "features_per_level": 2}
"""The crafted runs' SDF field: small, so that the control run is fast."""
FIELD_LINE = "    sdf_field:"


def small_config_text() -> str:
    """The fixture config.yml with :data:`SMALL` in its ``sdf_field`` block."""
    text = FIXTURE.read_text()
    for key, value in SMALL.items():
        text = set_field_key(text, key, str(value))
    return text


def set_field_key(text: str, key: str, value: str | None) -> str:
    """``text`` with the ``sdf_field`` block's ``key`` set to the YAML ``value`` (None: removed)."""
    head, block = text.split(FIELD_LINE, 1)
    pattern = re.compile(rf"^      {re.escape(key)}:.*$\n", re.M)
    assert pattern.search(block), key
    block = pattern.sub("" if value is None else f"      {key}: {value}\n".replace("\\", "\\\\"), block, count=1)
    return head + FIELD_LINE + block


def with_root_keys(text: str, lines: list[str]) -> str:
    """``text`` with YAML ``lines`` added at the root mapping, before its first key (anchors used below)."""
    first = "_target: !!python/name:nerfstudio.engine.trainer.Trainer ''\n"
    assert first in text
    return text.replace(first, "".join(line + "\n" for line in lines) + first, 1)


def bomb_anchors(levels: int = 9, width: int = 9) -> list[str]:
    """A billion-laughs list: ``*l{levels}`` stands for ``width ** (levels + 1)`` strings."""
    lines = [f"lol0: &l0 [{', '.join(['lol'] * width)}]"]
    lines += [f"lol{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]" for i in range(1, levels + 1)]
    return lines


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    """A nerfstudio checkpoint of :data:`SMALL`'s field (hnf's module, nerfstudio's key names)."""
    settings = NerfstudioSdfConfig(**SMALL).validated()
    torch.manual_seed(0)
    module = NerfstudioSdf(settings)
    with torch.no_grad():
        for parameter in module.parameters():  # it starts at zeros (weight_v: 0/0), made to be loaded
            parameter.uniform_(0.1, 0.5)
    pipeline = {f"_model.field.{k}": v.detach().clone() for k, v in module.state_dict().items()}
    pipeline["_model.field_background"] = torch.zeros(1)
    path = tmp_path_factory.mktemp("weights") / "step-000002000.ckpt"
    torch.save({"step": 2000, "pipeline": pipeline, "optimizers": {}, "schedulers": {}}, path)
    return path


def make_run(folder: Path, weights: Path, text: str | None = None) -> Path:
    """A run folder as nerfstudio's trainer lays it out, its config.yml ``text`` (default: the small one)."""
    run = folder / "outputs" / "dtu-scan65" / "neus-facto" / "2026-12-19_120000"
    (run / "nerfstudio_models").mkdir(parents=True)
    shutil.copy(weights, run / "nerfstudio_models" / weights.name)
    (run / "config.yml").write_text(small_config_text() if text is None else text)
    return run


CHILD_CASES = {"bomb-num-levels", "bomb-hidden-dim", "bomb-method-name", "bomb-merge-keys", "deep-nesting",
               "deep-by-aliases", "recursive-alias", "num-levels-hex-huge", "target-nerfacto", "target-apply",
               "smoothstep-sometimes", "use-hash-nan", "use-grid-feature-list", "num-levels-float",
               "hidden-dim-string", "long-method-no-field"}
"""The config cases run in a bounded child process (the classes of issue 40 and those that could
exhaust memory or time); the other variations run the same command in-process (a child costs a
torch import, seconds each)."""


@pytest.fixture(scope="module")
def points(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("points") / "points.npy"
    np.save(path, np.random.default_rng(0).uniform(-0.5, 0.5, (8, 3)).astype(np.float32))
    return path


def normals_command(run: Path, points: Path, out: Path) -> list[str]:
    return ["normals", str(run), "--points", str(points), "-o", str(out)]


def assert_clean_refusal(run: Path, cwd: Path, points: Path, *needles: str, capsys=None,
                         seconds: float = 60.0) -> str:
    """``hnf normals run`` in a bounded child (in-process with ``capsys``): exit 1 or 2, one error
    line naming ``needles``, nothing written, no code run."""
    out = cwd / "normals.h5"
    start = time.monotonic()
    if capsys is None:
        result = run_limited(normals_command(run, points, out), cwd)
        code, err = result.returncode, result.stderr
    else:
        code, _, err = run_cli(normals_command(run, points, out), capsys)
    elapsed = time.monotonic() - start
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert code in (1, 2), (code, err[-2000:])
    assert "Traceback" not in err, err[-2000:]
    assert len(lines) == 1 and lines[0].startswith("error: "), err[-2000:]
    assert len(lines[0]) < 600, lines[0][:1000]  # bad values are quoted short
    for needle in needles:
        assert needle.lower() in lines[0].lower(), (needle, lines[0])
    assert not out.exists() and not list(cwd.glob("normals*"))
    assert not (cwd / "marker").exists() and not Path("marker").exists()
    assert elapsed < seconds, elapsed  # a child's start (torch import) dominates; a bomb took minutes
    return lines[0]


def test_the_small_run_folder_is_read_under_the_same_limit(tmp_path, weights, points):
    run = make_run(tmp_path, weights)
    result = run_limited(normals_command(run, points, tmp_path / "normals.h5"), tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "normals.h5").is_file()


def _edit(key: str, value: str | None):
    return lambda text: set_field_key(text, key, value)


BOMB = bomb_anchors()
HEX_HUGE = "0x" + "f" * 5000  # YAML 1.1 hex: no digit limit in int(), 20,000 bits

FIELD_CASES = {
    # the alias bomb of issue 40, as a setting: refused while loading, before any value is formatted
    "bomb-num-levels": (lambda t: with_root_keys(_edit("num_levels", "*l9")(t), BOMB), ("aliases", "nodes")),
    "bomb-hidden-dim": (lambda t: with_root_keys(_edit("hidden_dim", "*l9")(t), BOMB), ("aliases", "nodes")),
    "bomb-method-name": (lambda t: with_root_keys(t.replace("method_name: neus-facto", "method_name: *l9"), BOMB),
                         ("nodes",)),
    "bomb-merge-keys": (lambda t: with_root_keys(t, ["m0: &m0 {a: 1, b: 2}"] + [
        f"m{i}: &m{i} {{<<: [{', '.join([f'*m{i - 1}'] * 8)}]}}" for i in range(1, 9)]), ("nodes",)),
    "small-bomb-as-num-levels": (lambda t: with_root_keys(_edit("num_levels", "*l2")(t), bomb_anchors(2, 3)),
                                 ("num_levels", "an integer", "a list of 3 items")),
    # the field class: by _target and by tag
    "target-nerfacto": (_edit("_target", "!!python/name:nerfstudio.fields.nerfacto_field.NerfactoField ''"),
                        ("_target", "nerfstudio.fields.nerfacto_field.NerfactoField")),
    "target-os-system": (_edit("_target", "!!python/name:os.system ''"), ("_target", "os.system")),
    "target-apply": (_edit("_target", "!!python/object/apply:os.system ['touch marker']"),
                     ("_target", "a mapping")),
    "target-number": (_edit("_target", "3"), ("_target", "3")),
    "tag-nerfacto": (lambda t: t.replace("sdf_field: !!python/object:nerfstudio.fields.sdf_field.SDFFieldConfig",
                                         "sdf_field: !!python/object:nerfstudio.fields.nerfacto_field."
                                         "NerfactoFieldConfig"), ("NerfactoFieldConfig",)),
    "tag-long": (lambda t: t.replace("sdf_field: !!python/object:nerfstudio.fields.sdf_field.SDFFieldConfig",
                                     "sdf_field: !!python/object:" + "x." * 3000 + "SDFFieldConfig"),
                 ("the SDF field is a",)),
    # settings checked, not coerced
    "smoothstep-sometimes": (_edit("smoothstep", "sometimes"), ("smoothstep", "boolean", "'sometimes'")),
    "use-hash-nan": (_edit("use_hash", ".nan"), ("use_hash", "boolean", "nan")),
    "use-grid-feature-list": (_edit("use_grid_feature", "[1, 2]"), ("use_grid_feature", "a list of 2 items")),
    "weight-norm-one": (_edit("weight_norm", "1"), ("weight_norm", "boolean")),
    "use-hash-null": (_edit("use_hash", "null"), ("use_hash", "null")),
    "num-levels-float": (_edit("num_levels", "4.0"), ("num_levels", "an integer", "4.0")),
    "num-levels-huge": (_edit("num_levels", "1.0e+300"), ("num_levels", "an integer")),
    "num-levels-hex-huge": (_edit("num_levels", HEX_HUGE), ("num_levels", "an integer of")),
    "num-levels-negative": (_edit("num_levels", "-3"), ("num_levels", "from 1 to 64", "-3")),
    "num-levels-bool": (_edit("num_levels", "true"), ("num_levels", "an integer", "true")),
    "log2-hashmap-huge": (_edit("log2_hashmap_size", "62"), ("log2_hashmap_size", "from 4 to 30")),
    "hidden-dim-string": (_edit("hidden_dim", "'256'"), ("hidden_dim", "an integer", "'256'")),
    "hidden-dim-long-string": (_edit("hidden_dim", "'" + "9" * 10000 + "'"), ("hidden_dim", "...")),
    "hidden-dim-mapping": (_edit("hidden_dim", "{a: 1, b: 2}"), ("hidden_dim", "a mapping of 2 keys")),
    "max-res-timestamp": (_edit("max_res", "2026-12-19"), ("max_res", "a date")),
    "encoding-periodic": (_edit("encoding_type", "periodic"), ("encoding_type", "'periodic'")),
    "encoding-list": (_edit("encoding_type", "[hash]"), ("encoding_type", "a string")),
    # the document's shape
    "deep-nesting": (lambda t: with_root_keys(t, ["deep: " + "[" * 5000 + "]" * 5000]), ("deeper than 64",)),
    "deep-mapping": (lambda t: with_root_keys(t, ["deep: " + "{a: " * 200 + "1" + "}" * 200]), ("deeper than 64",)),
    "deep-by-aliases": (lambda t: with_root_keys(t, ["d0: &d0 " + "[" * 40 + "]" * 40, "d1: &d1 " + "[" * 30
                                                     + "*d0" + "]" * 30]), ("deeper than 64", "aliases")),
    "recursive-alias": (lambda t: with_root_keys(t, ["loop: &loop [*loop]"]), ("recursive",)),
    "two-documents": (lambda t: t + "---\nsecond: 1\n", ("single document",)),
    "undefined-alias": (_edit("num_levels", "*nowhere"), ("alias",)),
    "huge-decimal": (_edit("num_levels", "9" * 5000), ("digits",)),
    "python-object-apply-root": (lambda t: "!!python/object/apply:os.system ['touch marker']\n",
                                 ("a run whose config names no method", "without an SDF field")),
    "not-a-mapping": (lambda t: "- 1\n- 2\n", ("a list of 2 items", "not a mapping")),
    "no-method-no-field": (lambda t: "pipeline: {model: {}}\n", ("a run whose config names no method",)),
    "long-method-no-field": (lambda t: "method_name: '" + "m" * 100_000 + "'\n", ("run", "without an SDF field")),
    "nerf-method": (lambda t: t.split(FIELD_LINE)[0].replace("NeuSFactoModelConfig", "NerfactoModelConfig"),
                    ("a neus-facto run (NerfactoModelConfig), without an SDF field",)),
}


@pytest.mark.parametrize("case", sorted(FIELD_CASES))
def test_crafted_config_is_refused(tmp_path, weights, points, case, capsys):
    edit, needles = FIELD_CASES[case]
    run = make_run(tmp_path / "run", weights, edit(small_config_text()))
    assert_clean_refusal(run, tmp_path, points, *needles, capsys=None if case in CHILD_CASES else capsys)


def _sdfstudio_text() -> str:
    text = small_config_text().replace("!!python/object:nerfstudio.engine.trainer.TrainerConfig",
                                       "!!python/object:nerfstudio.configs.base_config.Config")
    text = (text.replace("      features_per_level:", "      hash_features_per_level:")
            .replace("      smoothstep:", "      hash_smoothstep:")
            .replace("      use_hash: true\n",
                     "      position_encoding_max_degree: 6\n      use_position_encoding: true\n")
            .replace("    sdf_field:", "    scene_contraction_norm: inf\n    sdf_field:"))
    return text


SDFSTUDIO_CASES = {
    "contraction-l3": (lambda t: t.replace("scene_contraction_norm: inf", "scene_contraction_norm: l3"),
                       ("scene_contraction_norm", "'inf', 'l2', 'none'", "'l3'")),
    "contraction-list": (lambda t: t.replace("scene_contraction_norm: inf", "scene_contraction_norm: [inf]"),
                         ("scene_contraction_norm", "a list of 1 item")),
    "pe-degree-huge": (_edit("position_encoding_max_degree", "100000"), ("position_encoding_max_degree", "0 to 32")),
    "hash-smoothstep-string": (_edit("hash_smoothstep", "'yes'"), ("hash_smoothstep", "boolean")),
    "off-axis": (lambda t: _edit("weight_norm", "true\n      off_axis: true")(t), ("off_axis",)),
    "off-axis-nan": (lambda t: _edit("weight_norm", "true\n      off_axis: .nan")(t), ("off_axis", "boolean")),
}


def test_the_sdfstudio_control_is_read(tmp_path, weights):
    run = make_run(tmp_path, weights, _sdfstudio_text())
    settings, summary = nerfstudio.sdf_field_config(nerfstudio.load_run_config(run / "config.yml"), "run")
    assert summary["flavour"] == "sdfstudio" and settings.contraction == "inf" and settings.pe_frequencies == 6
    assert settings.use_grid_feature and settings.smoothstep  # read from the hash_* / sdfstudio keys
    ckpt = nerfstudio.read_nerfstudio_run(run)
    assert ckpt.source["flavour"] == "sdfstudio"
    text = _sdfstudio_text().replace("scene_contraction_norm: inf", "scene_contraction_norm: l2")
    settings, _ = nerfstudio.sdf_field_config(parse_plain_yaml(text, "cfg", ""), "run")
    assert settings.contraction == "l2"


@pytest.mark.parametrize("case", sorted(SDFSTUDIO_CASES))
def test_crafted_sdfstudio_config_is_refused(tmp_path, weights, points, case, capsys):
    edit, needles = SDFSTUDIO_CASES[case]
    run = make_run(tmp_path / "run", weights, edit(_sdfstudio_text()))
    assert_clean_refusal(run, tmp_path, points, *needles, capsys=capsys)


def _fifo(path: Path) -> None:
    os.mkfifo(path)


FILE_CASES = {
    "config-is-a-folder": (lambda run: ((run / "config.yml").unlink(), (run / "config.yml").mkdir()),
                           ("config.yml is a folder",)),
    "config-is-a-fifo": (lambda run: ((run / "config.yml").unlink(), _fifo(run / "config.yml")), ("FIFO",)),
    "config-is-dev-zero": (lambda run: ((run / "config.yml").unlink(), (run / "config.yml").symlink_to("/dev/zero")),
                           ("character device",)),
    "config-too-large": (lambda run: (run / "config.yml").write_text("a: b\n" * (2**20)), ("bytes",)),
    "config-not-utf8": (lambda run: (run / "config.yml").write_bytes(b"method_name: \xff\xfe\n"), ("UTF-8",)),
    "checkpoint-is-dev-zero": (lambda run: ((run / "nerfstudio_models" / "step-000002000.ckpt").unlink(),
                                            (run / "nerfstudio_models" / "step-000002000.ckpt").symlink_to(
                                                "/dev/zero")), ("character device",)),
    "checkpoint-is-a-fifo": (lambda run: ((run / "nerfstudio_models" / "step-000002000.ckpt").unlink(),
                                          _fifo(run / "nerfstudio_models" / "step-000002000.ckpt")), ("FIFO",)),
    "dataparser-is-a-fifo": (lambda run: _fifo(run / "dataparser_transforms.json"), ("FIFO",)),
    "dataparser-too-large": (lambda run: (run / "dataparser_transforms.json").write_text(" " * (2**20 + 1)),
                             ("larger than 1 MB",)),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_non_regular_and_oversized_files_are_refused_in_a_bounded_child(tmp_path, weights, points, case):
    edit, needles = FILE_CASES[case]
    run = make_run(tmp_path / "run", weights)
    edit(run)
    line = assert_clean_refusal(run, tmp_path, points, *needles)
    assert "inside it" not in line


def test_a_config_yml_folder_given_directly_names_itself(tmp_path, weights, points, capsys):
    run = make_run(tmp_path / "run", weights)
    (run / "config.yml").unlink()
    (run / "config.yml").mkdir()
    line = assert_clean_refusal(run / "config.yml", tmp_path, points, "config.yml is a folder", capsys=capsys)
    assert "inside it" not in line


def test_other_frameworks_config_yaml_is_not_claimed(tmp_path):
    """A folder with a config.yaml but no nerfstudio_models/ and no nerfstudio tags (a Neuralangelo
    log folder, say) is left to the other layouts."""
    (tmp_path / "config.yaml").write_text("model:\n  object:\n    sdf:\n      mlp: {hidden_dim: 256}\n")
    assert nerfstudio.find_run(tmp_path) is None and nerfstudio.find_run(tmp_path / "config.yaml") is None
    (tmp_path / "config.yaml").write_text(FIXTURE.read_text())
    assert nerfstudio.find_run(tmp_path) == (tmp_path / "config.yaml", None)


# --- unit tests: hnf_cli.io.safe_yaml ------------------------------------------------------------


@pytest.mark.parametrize("module", [safe_yaml, config_schema])
def test_docstring_examples_hold(module):
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_an_alias_bomb_is_refused_before_it_is_expanded():
    text = "\n".join(bomb_anchors(9, 9) + ["num_levels: *l9"])  # 9^10 = 3.5e9 strings once expanded
    tracemalloc.start()
    start = time.monotonic()
    with pytest.raises(HnfError, match="more than 200000 nodes once its aliases are expanded"):
        parse_plain_yaml(text, "config", "fix")
    elapsed = time.monotonic() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 4 * 2**20, peak
    assert elapsed < 5.0, elapsed  # milliseconds unloaded; generous for a shared machine


def test_the_composed_node_count_is_bounded_while_composing():
    text = "many: [" + ", ".join(["0"] * 2000) + "]\n"
    with pytest.raises(HnfError, match=r"\(it holds more than 1000 nodes\); fix"):
        parse_plain_yaml(text, "cfg", "fix", max_nodes=1000)
    assert len(parse_plain_yaml(text, "cfg", "fix", max_nodes=2003)["many"]) == 2000


def test_the_expanded_count_counts_each_alias_use():
    # 1 root + 3 keys + [a] (1 + 2) + [b] (1 + 2 * 3) + [c] (1 + 2 * 7) = 29 nodes once expanded
    text = "a: &a [x, x]\nb: &b [*a, *a]\nc: [*b, *b]\n"
    assert parse_plain_yaml(text, "cfg", "", max_nodes=29) == {"a": ["x", "x"], "b": [["x", "x"]] * 2,
                                                               "c": [[["x", "x"]] * 2] * 2}
    with pytest.raises(HnfError, match="more than 28 nodes"):
        parse_plain_yaml(text, "cfg", "", max_nodes=28)


def test_python_tags_are_read_as_data_and_nothing_runs(tmp_path):
    marker = tmp_path / "marker"
    text = (f"run: !!python/object/apply:os.system ['touch {marker}']\n"
            "new: !!python/object/new:collections.OrderedDict {args: [[[a, 1]]]}\n"
            "path: !!python/object/apply:pathlib.PosixPath [data, scan65]\n"
            "empty_path: !!python/object/apply:pathlib.PosixPath []\n"
            "one_string_path: !!python/object/apply:pathlib.PosixPath data/scan65\n"
            "name: !!python/name:os.system ''\n"
            "module: !!python/module:os ''\n"
            "tuple: !!python/tuple [1, 2]\n"
            "object: !!python/object:pkg.Config {a: 1}\n")
    data = parse_plain_yaml(text, "cfg", "")
    assert data == {"run": {"__apply__": "os.system", "args": [f"touch {marker}"]},
                    "new": {"__apply__": "collections.OrderedDict", "args": [[["a", 1]]]},
                    "path": "data/scan65", "empty_path": ".", "one_string_path": "data/scan65",
                    "name": "os.system", "module": "os", "tuple": [1, 2],
                    "object": {"a": 1, "__class__": "pkg.Config"}}
    assert not marker.exists()


def _strip_python_tags(text: str) -> str:
    """An independent plain reading of a yaml.dump: drop the Python tags (objects -> their mapping,
    names -> their dotted name), then yaml.safe_load."""
    text = re.sub(r"!!python/name:(\S+) ''", r"\1", text)
    text = re.sub(r"!!python/object/apply:pathlib\.PosixPath\s*\n((?:\s*- .*\n)+)",
                  lambda m: "/".join(re.findall(r"- (.*)", m.group(1))) + "\n", text)
    return re.sub(r"!!python/(object(/apply)?:\S+|tuple)", "", text)


def test_the_fixture_reads_as_an_independent_plain_reading_does():
    data = load_plain_yaml(FIXTURE, "config", "")
    field = data["pipeline"]["model"]["sdf_field"]
    reference = yaml.safe_load(_strip_python_tags(FIXTURE.read_text()))["pipeline"]["model"]["sdf_field"]
    assert {k: v for k, v in field.items() if k != "__class__"} == reference
    assert field["__class__"] == "nerfstudio.fields.sdf_field.SDFFieldConfig"
    assert data["relative_model_dir"] == "nerfstudio_models" and data["data"] == "data/sdfstudio-demo-data/dtu-scan65"


def test_safe_dump_of_the_plain_data_loads_identically():
    data = load_plain_yaml(FIXTURE, "config", "")
    for dump in (yaml.safe_dump, yaml.dump):
        assert parse_plain_yaml(dump(data), "config", "") == data
    settings = nerfstudio.sdf_field_config(data, "run")
    assert nerfstudio.sdf_field_config(parse_plain_yaml(yaml.safe_dump(data), "config", ""), "run") == settings


def test_nerfstudios_own_dump_names_a_field_class_hnf_reads():
    """yaml.dump of nerfstudio 1.1.5's own SDFFieldConfig: its tag and _target are the known class."""
    fields = pytest.importorskip("nerfstudio.fields.sdf_field", reason="nerfstudio 1.1.5 is installed by make setup")
    config = fields.SDFFieldConfig(num_layers=3, hidden_dim=32, use_grid_feature=True, smoothstep=False)
    plain = parse_plain_yaml(yaml.dump({"sdf_field": config}), "config", "")["sdf_field"]
    assert nerfstudio.SDF_FIELD_CLASSES[plain["__class__"]] == plain["_target"]
    settings, summary = nerfstudio.sdf_field_config({"pipeline": {"model": {"sdf_field": plain}}}, "run")
    assert (settings.num_layers, settings.hidden_dim, settings.use_grid_feature, settings.smoothstep) == \
        (3, 32, True, False)
    assert summary["flavour"] == "nerfstudio" and summary["method"] is None


def test_the_fixture_gives_the_settings_its_keys_say():
    """The fixture's SDFFieldConfig against nerfstudio's meaning of each key (read independently above)."""
    field = yaml.safe_load(_strip_python_tags(FIXTURE.read_text()))["pipeline"]["model"]["sdf_field"]
    settings, summary = nerfstudio.sdf_field_config(load_plain_yaml(FIXTURE, "config", ""), "run")
    expected = NerfstudioSdfConfig(
        flavour="nerfstudio", num_layers=field["num_layers"], hidden_dim=field["hidden_dim"],
        geo_feat_dim=field["geo_feat_dim"], use_grid_feature=field["use_grid_feature"],
        grid_type="Hash" if field["use_hash"] else "Dense", num_levels=field["num_levels"],
        features_per_level=field["features_per_level"], log2_hashmap_size=field["log2_hashmap_size"],
        base_res=field["base_res"], max_res=field["max_res"], smoothstep=field["smoothstep"],
        weight_norm=field["weight_norm"])
    assert settings == expected.validated()
    assert summary == {"method": "neus-facto", "model": "NeuSFactoModelConfig", "flavour": "nerfstudio"}


def test_load_plain_yaml_refuses_non_regular_and_large_files(tmp_path):
    with pytest.raises(HnfError, match="is a folder"):
        load_plain_yaml(tmp_path, "config", "fix")
    big = tmp_path / "big.yml"
    big.write_text("a: 1\n" * 100)
    with pytest.raises(HnfError, match="500 bytes, larger than the 100"):
        load_plain_yaml(big, "config", "fix", max_bytes=100)
    with pytest.raises(HnfError, match="does not exist"):
        load_plain_yaml(tmp_path / "missing.yml", "config", "fix")


# --- unit tests: hnf_cli.interop.config_schema ---------------------------------------------------

TABLE = (Setting("flag", bool, True), Setting("count", int, 16, low=1, high=64), Setting("scale", float, 1.0, low=0),
         Setting("mode", str, "hash", choices=("hash", "dense")), Setting("need", int, REQUIRED, name="needed"))


@pytest.mark.parametrize("key,value,needle", [
    ("flag", 0, "boolean"), ("flag", 1, "boolean"), ("flag", "true", "'true'"), ("flag", float("nan"), "nan"),
    ("flag", None, "null"), ("flag", [1, 2], "a list of 2 items"),
    ("count", True, "got true"), ("count", 16.0, "16.0"), ("count", "16", "'16'"), ("count", 1e300, "1e+300"),
    ("count", 10**400, "an integer of 401 digits"), ("count", 0, "from 1 to 64"), ("count", 65, "got 65"),
    ("scale", float("inf"), "inf"), ("scale", float("nan"), "finite"), ("scale", True, "true"),
    ("scale", "1.0", "'1.0'"), ("scale", 10**400, "an integer of"), ("scale", -0.5, "at least 0"),
    ("mode", 3, "a string"), ("mode", "dens", "one of 'hash', 'dense'"), ("mode", {"a": 1}, "a mapping of 1 key"),
])
def test_read_settings_refuses_what_the_declaration_does_not_allow(key, value, needle):
    with pytest.raises(HnfError) as caught:
        read_settings({"need": 1, key: value}, TABLE, "cfg x", "the fix")
    message = str(caught.value)
    assert message.startswith(f"cfg x: {key} must be ") and message.endswith("; the fix"), message
    assert needle in message, message


def test_read_settings_gives_values_defaults_and_names():
    values = read_settings({"need": 3, "count": 64, "scale": 2, "unknown": [1] * 10, "flag": False}, TABLE, "cfg")
    assert values == {"flag": False, "count": 64, "scale": 2.0, "mode": "hash", "needed": 3}
    assert isinstance(values["scale"], float)
    with pytest.raises(HnfError, match="cfg: need is missing"):
        read_settings({}, TABLE, "cfg")
    with pytest.raises(HnfError, match="must be a mapping, got a list of 1 item; fix"):
        read_settings([1], TABLE, "cfg", "fix")


def test_short_never_formats_a_large_structure():
    shared = ["lol"] * 10
    for _ in range(9):
        shared = [shared] * 10  # 10^10 strings if formatted
    start = time.monotonic()
    assert short(shared) == "a list of 10 items"
    assert short({"k": shared}) == "a mapping of 1 key"
    assert time.monotonic() - start < 1.0
    assert short("a\nb" * 100, limit=10).endswith("...") and "\n" not in short("a\nb" * 100)
    assert short(-(10**4400)) == "an integer of 4401 digits"
    assert short(1.5) == "1.5" and short(math.pi, limit=5) == "3.141..."
    assert short(b"xyz") == "3 bytes" and short(datetime.date(2026, 12, 19)) == "a date"


# ------------------------------------------------------------ dataparser_transforms.json, strictly read

def _dataparser(scale: str = "1", entry: str = "0", rows: str | None = None) -> str:
    """dataparser_transforms.json text: identity rotation, translation x ``entry``, ``scale``."""
    rows = rows or "[[1, 0, 0, " + entry + "], [0, 1, 0, 0], [0, 0, 1, 0]]"
    return '{"transform": ' + rows + ', "scale": ' + scale + "}"


SCALE_RANGE = "scale must be a finite number from 1e-06 to 1000000.0, got"


@pytest.mark.parametrize("text, needle", [
    (_dataparser(scale="1" + "0" * 400), SCALE_RANGE + " an integer of 401 digits"),
    (_dataparser(scale='"2"'), SCALE_RANGE + " '2'"),
    (_dataparser(scale="true"), SCALE_RANGE + " true"),
    (_dataparser(scale="1e300"), SCALE_RANGE + " 1e+300"),
    (_dataparser(entry="1" + "0" * 400), "transform[0][3] must be a finite number"),
    (_dataparser(entry="1e300"), "transform[0][3] must be a finite number"),
    (_dataparser(entry='"1"'), "transform[0][3] must be a finite number"),
    (_dataparser(rows="[[1, 0, 0], [0, 1, 0], [0, 0, 1]]"), "transform must be 3 rows of 4 numbers"),
    ('{"scale": 1}', "transform must be 3 rows of 4 numbers"),
    ("[1, 2]", "must be a mapping"),
], ids=["huge-int-scale", "string-scale", "bool-scale", "1e300-scale", "huge-int-entry", "1e300-entry",
        "string-entry", "3x3", "no-transform", "a-list"])
def test_dataparser_transforms_are_read_strictly(tmp_path, text, needle):
    (tmp_path / "dataparser_transforms.json").write_text(text)
    with pytest.raises(HnfError) as info:
        nerfstudio.dataparser_frame(tmp_path)
    message = str(info.value)
    assert needle in message and "dataparser_transforms.json" in message and "\n" not in message
    assert "OverflowError" not in message


def test_a_valid_dataparser_transform_gives_its_frame(tmp_path):
    """x_scene = s (R x + t): centre -R^T t, computed here by hand for a quarter turn about z."""
    (tmp_path / "dataparser_transforms.json").write_text(
        '{"transform": [[0, -1, 0, 0.5], [1, 0, 0, 0], [0, 0, 1, -2]], "scale": 0.25}')
    rotation, center, scale = nerfstudio.dataparser_frame(tmp_path)
    assert rotation == (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert center == [0.0, 0.5, 2.0] and scale == 0.25
