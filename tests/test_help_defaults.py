"""Every default a help text names is the default the code uses.

Each option's help is scanned for ``default VALUE`` / ``default: VALUE`` (a number, a power such
as ``2^18``, a fraction, or a sampler name) and for the per-operator lists of ``--k`` and
``--sampler`` (``Default: 128 (linear fit: normals), 256 (quadratic fit...), ...``). A value is
compared with the option's own default where it has one, else with the code's default that the
option stands for (the table below, read from the code, never written out here). A help text that
names a default of an option missing from the table fails: the check must stay complete.
"""

from __future__ import annotations

import math
import re
from typing import Any

import pytest
from typer.main import get_command

from hnf_cli.cli.app import app
from hnf_cli.methods import FIT_SAMPLES
from hnf_cli.operators.sampling import SAMPLERS

NUMBER = r"\d+(?:\.\d+)?(?:e[-+]?\d+)?(?:\^\d+)?(?:/\d+)?"
VALUE = rf"(?:{NUMBER}|{'|'.join(sorted(map(re.escape, SAMPLERS), key=len, reverse=True))})(?![\w-])"
# "default 3e-3", "default: 19", "Default 2": a value right after the word (an "is" allowed)
STATED = re.compile(rf"\bdefaults?:?\s+(?:is\s+)?({VALUE})", re.I)
# the per-operator lists: "Default: V (linear fit...), V (quadratic fit...), V (GAD)"
PER_OPERATOR = re.compile(rf"({VALUE}) \((linear|quadratic|GAD)\b")
OPERATOR = {"linear": "linear", "quadratic": "quadratic", "GAD": "gad"}


def code_default(command: str, option: str) -> object:
    """The default the code applies where an option's own default is None (or names another's)."""
    from hnf_cli.fields.config import FieldConfig
    from hnf_cli.jobs.render import TRACE_CHUNK
    from hnf_cli.jobs.stream import STREAM_BLOCK
    from hnf_cli.operators.engine import DEFAULT_MAX_MEMORY_MB
    from hnf_cli.training.finetune import FinetuneConfig

    finetune = FinetuneConfig()
    table = {
        ("train", "--log2-table-size"): FieldConfig().log2_table_size,
        ("finetune", "--sigma"): finetune.sigmas[0],
        ("finetune", "--steps"): finetune.steps,
        ("finetune", "--warmup"): finetune.warmup,
        ("finetune", "--weight-average"): finetune.weight_average,
        ("finetune", "--lambda"): finetune.lam,
        ("finetune", "--surface-weight"): finetune.surface_weight,
        ("finetune", "--jitter"): finetune.jitter,
        ("*", "--max-memory"): DEFAULT_MAX_MEMORY_MB,
        ("*", "--points"): STREAM_BLOCK,  # the block size it reads in (--chunk's default for streaming)
        ("render", "--chunk"): TRACE_CHUNK,
        ("batch", "--workers"): 2,  # hnf_cli/jobs/scale.py's fallback, checked by test_batch_workers_default
    }
    for key in ((command, option), ("*", option)):
        if key in table:
            return table[key]
    raise AssertionError(f"hnf {command} {option}'s help names a default: add it to code_default()")


def parse_value(text: str) -> object:
    if text in SAMPLERS:
        return text
    if "^" in text:
        base, power = text.split("^")
        return float(base) ** int(power)
    if "/" in text:
        numerator, denominator = text.split("/")
        return float(numerator) / float(denominator)
    return float(text)


def same(stated: object, actual: object) -> bool:
    if isinstance(stated, str) or isinstance(actual, str) and not re.fullmatch(NUMBER, str(actual)):
        return str(stated) == str(actual)
    return math.isclose(float(stated), float(actual), rel_tol=1e-9)


def options() -> list[tuple[str, Any]]:
    command = get_command(app)
    return [(name, p) for name, sub in command.commands.items() for p in sub.params
            if p.param_type_name == "option" and p.help]


def wrong_defaults(command: str, option: Any, help_text: str) -> list[str]:
    """Each default ``help_text`` names that the code does not use, as a message."""
    problems = []
    name = max(option.opts, key=len)
    per_operator = PER_OPERATOR.findall(help_text) if re.search(r"\bdefault:", help_text, re.I) else []
    if per_operator:
        index = {"--k": 1, "--sampler": 0}.get(name)
        assert index is not None, f"hnf {command} {name}: a per-operator default list on an unknown option"
        for value, operator in per_operator:
            actual = FIT_SAMPLES[OPERATOR[operator]][index]
            if not same(parse_value(value), actual):
                problems.append(f"hnf {command} {name}: help says {value} for {operator}, the code uses {actual}")
        listed = {OPERATOR[op] for _, op in per_operator}
        if listed != set(FIT_SAMPLES):
            problems.append(f"hnf {command} {name}: help lists defaults for {sorted(listed)}, the code has "
                            f"{sorted(FIT_SAMPLES)}")
        return problems
    for value in STATED.findall(help_text):
        actual = option.default if option.default is not None else code_default(command, name)
        if not same(parse_value(value), actual):
            problems.append(f"hnf {command} {name}: help says default {value}, the code uses {actual}")
    return problems


OPTIONS = options()


@pytest.mark.parametrize(("command", "option"), OPTIONS, ids=[f"{c} {max(o.opts, key=len)}" for c, o in OPTIONS])
def test_help_names_the_default_the_code_uses(command: str, option: Any):
    assert not wrong_defaults(command, option, option.help)


def test_the_per_operator_lists_are_there():
    """--k and --sampler of the query commands state each operator's default (not a shared number)."""
    stated = {(c, max(o.opts, key=len)) for c, o in OPTIONS if PER_OPERATOR.search(o.help or "")}
    for command in ("normals", "curvature", "evaluate", "sweep-sigma", "render", "mesh"):
        assert {(command, "--k"), (command, "--sampler")} <= stated, command
    assert not {("finetune", "--k"), ("finetune", "--sampler")} & stated, "finetune has its own k and sampler"


def test_batch_workers_default():
    """The one default of the table above that lives inside a function: hnf batch's local workers."""
    from pathlib import Path

    source = (Path(__file__).resolve().parents[1] / "hnf_cli" / "jobs" / "scale.py").read_text()
    assert re.search(r"elif workers is None:\n\s+workers = 2\n", source), "hnf batch's default workers changed"


# --- the check can fail --------------------------------------------------------------------------

def _option(command: str, name: str) -> Any:
    return next(o for c, o in OPTIONS if c == command and name in o.opts)


@pytest.mark.parametrize(("command", "name", "wrong", "needle"), [
    ("normals", "--k", "Default: 128 (linear fit: normals), 128 (quadratic fit), 128 (GAD).", "128 for quadratic"),
    ("normals", "--sampler", "Default: sobol-antithetic (linear fit), sobol (quadratic fit), sobol-antithetic "
     "(GAD).", "sobol-antithetic for GAD"),
    ("normals", "--k", "Default: 128 (linear fit: normals).", "lists defaults for ['linear']"),
    ("finetune", "--lambda", "Weight (the paper: 1; default 1e-2).", "default 1e-2"),
    ("finetune", "--k", "Samples per target point (default 128).", "default 128"),
    ("evaluate", "--eval-points", "Ground-truth samples (default 2^16).", "default 2^16"),
    ("normals", "--max-memory", "Budget in MB (default: 256).", "default 256"),
])
def test_a_wrong_default_is_caught(command: str, name: str, wrong: str, needle: str):
    problems = wrong_defaults(command, _option(command, name), wrong)
    assert any(needle in p for p in problems), problems


def test_an_unlisted_option_naming_a_default_fails():
    with pytest.raises(AssertionError, match="add it to code_default"):
        wrong_defaults("normals", _option("normals", "--frame"), "Frame (default 3).")
