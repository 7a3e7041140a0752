"""Every code block in README.md and docs/*.md runs as written, or is checked against the CLI.

- ``python`` blocks run: those of one file in order, in one namespace, in a scratch folder
  that holds ``runs/quickstart/torus.ckpt`` (a small field of the name `make demo` writes);
  the tutorial pages (``docs/tutorial-*.md``) run whole, shell blocks too, in
  tests/test_docs_tutorials.py.
- ``sh`` / ``bash`` blocks are checked, not run (most start long jobs): each ``hnf`` command's
  subcommand and options must be in ``hnf SUB --help``; each ``make`` target must be a rule of
  the Makefile and each ``VAR=value`` a variable it uses; each ``python examples/X.py``
  option must be in the script's ``--help``; other programs must be known ones.
- ``text`` blocks (sample output) are not run; a block with no language fails the suite.
- A block preceded by ``<!-- skip-snippet: reason -->`` is skipped, and shows as a skipped
  test with its reason.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PYTHON_LANGS = {"python", "py"}
SHELL_LANGS = {"sh", "bash", "shell", "console"}
# fenced block: ```lang ... ``` at the start of a line; the skip marker on the last non-blank line before it
FENCE = re.compile(r"^```([\w-]*)[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)
SKIP = re.compile(r"<!--\s*skip-snippet:\s*(.*?)\s*-->\s*$")
# programs a shell block may call besides hnf, make and python: plain Unix tools
KNOWN_PROGRAMS = {"cat", "head", "tail", "echo", "ls", "mkdir", "cd", "export", "open", "meshlab", "time"}
# the checked programs, as a snippet may spell them
HNF = {"hnf", ".venv/bin/hnf"}
PYTHONS = {"python", "python3", ".venv/bin/python", "$(BIN)/python"}


@dataclass(frozen=True)
class Snippet:
    path: Path
    line: int  # of the opening fence, 1-based
    lang: str
    code: str
    skip: str | None  # the reason given by a skip-snippet marker

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def extract(path: Path) -> list[Snippet]:
    text = path.read_text()
    out = []
    for m in FENCE.finditer(text):
        before = [line for line in text[: m.start()].splitlines() if line.strip()]
        marker = SKIP.search(before[-1]) if before else None
        if marker and not marker.group(1):
            raise AssertionError(f"{path.name}: a skip-snippet marker needs a reason")
        line = text.count("\n", 0, m.start()) + 1
        out.append(Snippet(path, line, m.group(1).lower(), m.group(2), marker.group(1) if marker else None))
    return out


ALL = [s for f in FILES for s in extract(f)]
SHELL = [s for s in ALL if s.lang in SHELL_LANGS]
# tutorial pages run with their own data, shell blocks included: tests/test_docs_tutorials.py
PYTHON_FILES = sorted({s.path for s in ALL if s.lang in PYTHON_LANGS and not s.path.name.startswith("tutorial-")})


# --- the CLI and the Makefile as the checks see them -------------------------------------------

def _help(*args: str) -> str:
    env = {**os.environ, "COLUMNS": "300", "TERMINAL_WIDTH": "300", "NO_COLOR": "1"}
    run = subprocess.run([sys.executable, "-m", "hnf_cli", *args, "--help"], capture_output=True, text=True,
                         env=env, cwd=ROOT, timeout=120)
    assert run.returncode == 0, f"hnf {' '.join(args)} --help failed: {run.stderr}"
    return run.stdout


@cache
def hnf_subcommands() -> frozenset[str]:
    text = _help()
    commands = text[text.index("Commands"):]
    return frozenset(re.findall(r"^│\s+([a-z][\w-]*)\s", commands, flags=re.M))


@cache
def hnf_options(sub: str | None) -> frozenset[str]:
    """The option names (long and short) that ``hnf [SUB] --help`` lists in its tables."""
    names = set()
    for line in (_help(sub) if sub else _help()).splitlines():
        if line.startswith("│"):
            head = line[1:].split("<", 1)[0]  # the name columns, before the <type> column
            names.update(re.findall(r"(?<![\w-])(--?[A-Za-z][\w-]*)", head))
    return frozenset(names)


@cache
def script_options(script: str) -> frozenset[str]:
    run = subprocess.run([sys.executable, script, "--help"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, f"{script} --help failed: {run.stderr}"
    return frozenset(re.findall(r"(?<![\w-])(--?[A-Za-z][\w-]*)", run.stdout))


@cache
def makefile() -> tuple[frozenset[str], str]:
    text = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([A-Za-z0-9][\w.-]*)\s*:(?![:=])", text, flags=re.M))
    return frozenset(targets), text


# --- checking one shell command ----------------------------------------------------------------

def commands(code: str) -> list[list[str]]:
    """Simple commands of a shell block: continuations joined, comments dropped, split at
    ``|``, ``;``, ``&&``, ``||``, ``$(`` and ``)``; leading ``VAR=value`` words dropped."""
    out = []
    for line in code.replace("\\\n", " ").splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        lexer.commenters = "#"
        current: list[str] = []
        for token in [*lexer, ";"]:
            if token and set(token) <= set("|;&()<>"):
                while current and re.fullmatch(r"[A-Za-z_]\w*=.*", current[0]):
                    current.pop(0)
                if current:
                    out.append(current)
                current = []
            else:
                current.append(token)
    return out


def _option_name(token: str) -> str | None:
    if not token.startswith("-") or token == "-" or re.fullmatch(r"-?\d.*", token):
        return None  # a value: stdin/stdout, a negative number
    return token.split("=", 1)[0]


def check_hnf(words: list[str]) -> list[str]:
    args = words[1:]
    problems = []
    sub = next((a for a in args if not a.startswith("-")), None)
    if sub is None:
        unknown = [a for a in args if _option_name(a) and _option_name(a) not in hnf_options(None)]
        return [f"hnf has no option {a}" for a in unknown]
    if sub not in hnf_subcommands():
        return [f"hnf has no subcommand {sub!r} (it has: {', '.join(sorted(hnf_subcommands()))})"]
    known = hnf_options(sub)
    for a in args[args.index(sub) + 1:]:
        name = _option_name(a)
        if name and name not in known:
            problems.append(f"hnf {sub} has no option {name}")
    return problems


def check_make(words: list[str]) -> list[str]:
    targets, text = makefile()
    problems = []
    for w in words[1:]:
        if w.startswith("-"):
            continue  # make's own flags (-j2, -s, -n)
        if "=" in w:
            var = w.split("=", 1)[0]
            if not re.search(rf"\$\({re.escape(var)}\)|^{re.escape(var)}\s*[?:]?=", text, flags=re.M):
                problems.append(f"the Makefile does not use the variable {var}")
        elif w not in targets:
            problems.append(f"the Makefile has no target {w!r}")
    return problems


def check_python(words: list[str]) -> list[str]:
    script = next((w for w in words[1:] if w.endswith(".py")), None)
    if script is None:
        return [] if "-c" in words or "-m" in words else [f"cannot check {' '.join(words)}"]
    if not (ROOT / script).is_file():
        return [f"no script {script}"]
    known = script_options(script)
    args = words[words.index(script) + 1:]
    return [f"{script} has no option {n}" for a in args if (n := _option_name(a)) and n not in known]


def check_shell(code: str) -> list[str]:
    problems = []
    for words in commands(code):
        program = words[0]
        if program in HNF:
            problems += check_hnf(words)
        elif program == "make":
            problems += check_make(words)
        elif program in PYTHONS:
            problems += check_python(words)
        elif program == "bash" and len(words) > 1:
            if not (ROOT / words[1]).is_file():
                problems.append(f"no script {words[1]}")
        elif program not in KNOWN_PROGRAMS:
            problems.append(f"unknown program {program!r} (add it to KNOWN_PROGRAMS if it is meant)")
    return problems


# --- the tests -----------------------------------------------------------------------------------

def test_every_block_says_what_it_is():
    """An untagged block would go unchecked: each is python, shell, or ``text`` (output, not run)."""
    untagged = [s.where for s in ALL if s.lang not in PYTHON_LANGS | SHELL_LANGS | {"text"}]
    assert not untagged, f"code blocks without python/sh/text: {untagged}"


def test_there_are_snippets_to_check():
    assert len(SHELL) >= 10 and PYTHON_FILES, "the extraction found (almost) nothing: the fence regex is off"
    assert ROOT / "README.md" in PYTHON_FILES


@pytest.mark.parametrize("snippet", SHELL, ids=[s.where for s in SHELL])
def test_shell_snippet(snippet: Snippet):
    if snippet.skip:
        pytest.skip(f"{snippet.where}: {snippet.skip}")
    problems = check_shell(snippet.code)
    assert not problems, f"{snippet.where}:\n" + "\n".join(problems)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """A folder holding runs/quickstart/torus.ckpt: a small torus field (a few seconds)."""
    folder = tmp_path_factory.mktemp("snippets")
    (folder / "runs" / "quickstart").mkdir(parents=True)
    run = subprocess.run([sys.executable, "-m", "hnf_cli", "train", "--shape", "torus", "--steps", "30",
                          "--batch", "4096", "--pool-size", "32768", "--log2-table-size", "12",
                          "-o", "runs/quickstart/torus.ckpt", "--quiet"],
                         capture_output=True, text=True, cwd=folder, timeout=300)
    assert run.returncode == 0, run.stderr
    return folder


def run_python_blocks(snippets: list[Snippet], folder: Path) -> str:
    """Run the blocks in order in one namespace, in ``folder``; return what they printed."""
    namespace: dict = {"__name__": "__snippet__"}
    printed = io.StringIO()
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        for s in snippets:
            try:
                with contextlib.redirect_stdout(printed):
                    exec(compile(s.code, s.where, "exec"), namespace)
            except Exception as exc:
                raise AssertionError(f"{s.where}: the Python block raises {type(exc).__name__}: {exc}") from exc
    finally:
        os.chdir(cwd)
    return printed.getvalue()


@pytest.mark.parametrize("path", PYTHON_FILES, ids=[str(p.relative_to(ROOT)) for p in PYTHON_FILES])
def test_python_snippets(path: Path, scratch: Path):
    blocks = [s for s in ALL if s.path == path and s.lang in PYTHON_LANGS]
    skipped = [s for s in blocks if s.skip]
    run_python_blocks([s for s in blocks if not s.skip], scratch)
    if skipped:
        pytest.skip("; ".join(f"{s.where}: {s.skip}" for s in skipped) + " (the others ran)")


# --- the checks can fail -------------------------------------------------------------------------

@pytest.mark.parametrize(("code", "needle"), [
    ("hnf normals torus.ckpt --sigma 1e-2 --no-such-option 3", "hnf normals has no option --no-such-option"),
    ("hnf normal torus.ckpt", "no subcommand 'normal'"),
    ("x=$(hnf sweep-sigma a.ckpt --mesh m.obj --bogus) && echo $x", "hnf sweep-sigma has no option --bogus"),
    ("cat pts.xyz | hnf normals a.ckpt -p - -o - -Z | head", "hnf normals has no option -Z"),
    ("make no-such-target", "no target 'no-such-target'"),
    ("make table1 MESHEZ=../shared/meshes", "does not use the variable MESHEZ"),
    ("frobnicate --now", "unknown program 'frobnicate'"),
])
def test_shell_check_catches(code: str, needle: str):
    problems = check_shell(code)
    assert any(needle in p for p in problems), problems


def test_shell_check_passes_good_commands():
    code = ("hnf normals torus.ckpt --sigma=1e-2 -m fd --h 0.0156 -o - --points -   # a comment --nope\n"
            "make -j2 table1 THREADS=1 \\\n  ARCH=ngp\n")
    assert check_shell(code) == []


def test_python_check_catches_a_name_error(tmp_path: Path):
    bad = Snippet(ROOT / "README.md", 1, "python", "import torch\nckpt = hnf_cli.load_checkpoint('x.ckpt')\n", None)
    with pytest.raises(AssertionError, match="NameError"):
        run_python_blocks([bad], tmp_path)


def test_skip_marker_is_read(tmp_path: Path):
    page = tmp_path / "page.md"
    page.write_text("text\n\n<!-- skip-snippet: needs a GPU -->\n```python\nraise SystemExit\n```\n\n"
                    "```sh\nhnf --version\n```\n")
    first, second = extract(page)
    assert (first.lang, first.skip, first.line) == ("python", "needs a GPU", 4)
    assert (second.lang, second.skip) == ("sh", None)
