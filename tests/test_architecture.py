"""The package's shape (docs/architecture.md): one name, zenform, and imports that point one way.

Read from the source with `ast`, so a violation fails here whether or not the import
would run: experiments → world → agents → transport, only transport imports zenoh, and
the control law imports nothing that does I/O, keeps time or draws at random.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Highest first: a subpackage may import those below it, never one above.
LAYERS = ("experiments", "world", "agents", "transport")
SUBPACKAGES = frozenset(LAYERS)

# Within experiments, highest first (cli, view and bench sit above them all; errors and
# progress, below them all, serve every one).
EXPERIMENTS_LAYERS = ("analysis", "sweep", "run")
EXPERIMENTS_TOP = frozenset({"cli", "view", "bench"})

# The control law: a pure function of its inputs (no I/O, clock, random draws or asyncio).
LAW_MODULES = ("agents/law.py", "agents/state.py", "agents/fastlaw.py")
LAW_MAY_IMPORT = frozenset({"__future__", "math", "collections", "dataclasses", "typing",
                            "numpy"})  # fmt: skip
# ... and of zenform only the law itself and numba's decorator (fastlaw is compiled)
LAW_MAY_IMPORT_ZENFORM = frozenset({"zenform.agents.law", "zenform.agents.state",
                                    "zenform.agents.jit"})  # fmt: skip


def imported(source: str) -> list[tuple[int, str]]:
    """Each import of `source`: (line, dotted module name; a relative one as "." + its name)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append((node.lineno, "." * node.level + (node.module or "")))
    return found


def violations(subpackage: str, source: str) -> list[str]:
    """What in `source`, a module of `subpackage`, breaks the package's shape."""
    wrong = []
    for line, module in imported(source):
        parts = module.split(".")
        if module.startswith("."):
            wrong.append(f"line {line}: a relative import ({module}): name it from zenform")
        elif parts[0] in SUBPACKAGES:
            wrong.append(f"line {line}: imports {module} by its bare name, not zenform.{module}")
        elif parts[0] == "zenform" and len(parts) > 1 and parts[1] in SUBPACKAGES:
            if LAYERS.index(parts[1]) < LAYERS.index(subpackage):
                wrong.append(f"line {line}: {subpackage} imports {module}, a layer above it")
        elif parts[0] == "zenoh" and subpackage != "transport":
            wrong.append(f"line {line}: {subpackage} imports zenoh (only transport may)")
    return wrong


def experiments_violations(role: str, source: str) -> list[str]:
    """What in `source`, a module of experiments/`role`/, imports against the roles' order."""
    wrong = []
    for line, module in imported(source):
        parts = module.split(".")
        if parts[:2] != ["zenform", "experiments"] or len(parts) < 3:
            continue
        target = parts[2]
        above = target in EXPERIMENTS_TOP or (
            target in EXPERIMENTS_LAYERS
            and EXPERIMENTS_LAYERS.index(target) < EXPERIMENTS_LAYERS.index(role)
        )
        if above:
            wrong.append(f"line {line}: experiments.{role} imports {module}, a role above it")
    return wrong


def modules(subpackage: str) -> list[Path]:
    return sorted((ROOT / subpackage).rglob("*.py"))


def test_the_checker_catches_each_kind_of_violation():
    source = ("import agents.law\nfrom zenform.experiments.run.config import Config\n"
              "import zenoh\nfrom zenform.transport import codec\nimport numpy\n")  # fmt: skip
    assert violations("world", source) == [
        "line 1: imports agents.law by its bare name, not zenform.agents.law",
        "line 2: world imports zenform.experiments.run.config, a layer above it",
        "line 3: world imports zenoh (only transport may)",
    ]
    assert violations("transport", "import zenoh\n") == []
    assert violations("agents", "from ..world import sim\n") == [
        "line 1: a relative import (..world): name it from zenform"
    ]


@pytest.mark.parametrize("subpackage", LAYERS)
def test_imports_point_one_way(subpackage):
    files = modules(subpackage)
    assert len(files) >= 5  # the subpackage is where this test looks for it
    wrong = {
        str(f.relative_to(ROOT)): v for f in files if (v := violations(subpackage, f.read_text()))
    }
    assert wrong == {}


def test_the_checker_catches_an_import_against_the_roles_of_experiments():
    source = ("from zenform.experiments.analysis.runs import load_run\n"
              "from zenform.experiments.run.config import Config\n"
              "from zenform.experiments.cli import main\n")  # fmt: skip
    assert experiments_violations("sweep", source) == [
        "line 1: experiments.sweep imports zenform.experiments.analysis.runs, a role above it",
        "line 3: experiments.sweep imports zenform.experiments.cli, a role above it",
    ]
    assert experiments_violations("analysis", source) == [
        "line 3: experiments.analysis imports zenform.experiments.cli, a role above it"
    ]


@pytest.mark.parametrize("role", EXPERIMENTS_LAYERS)
def test_experiments_roles_import_one_way(role):
    files = sorted((ROOT / "experiments" / role).glob("*.py"))
    assert len(files) >= 4
    wrong = {
        f.name: v for f in files if (v := experiments_violations(role, f.read_text()))
    }
    assert wrong == {}


def test_the_tests_and_the_notebook_import_zenform_by_its_name():
    tests = sorted((ROOT / "tests").glob("*.py"))
    sources = {str(f.relative_to(ROOT)): f.read_text() for f in tests}
    notebook = json.loads((ROOT / "experiments" / "analysis.ipynb").read_text())
    sources["analysis.ipynb"] = "\n".join(
        "".join(cell["source"]) for cell in notebook["cells"] if cell["cell_type"] == "code"
    )
    bare = {
        name: [f"line {line}: {m}" for line, m in imported(text) if m.split(".")[0] in SUBPACKAGES]
        for name, text in sources.items()
    }
    assert {name: v for name, v in bare.items() if v} == {}
    assert any("zenform.experiments" in text for text in sources.values())


@pytest.mark.parametrize("path", LAW_MODULES)
def test_the_law_imports_nothing_with_a_clock_io_or_randomness(path):
    modules = {m for _, m in imported((ROOT / path).read_text())}
    ours = {m for m in modules if m.split(".")[0] == "zenform"}
    assert {m.split(".")[0] for m in modules - ours} <= LAW_MAY_IMPORT, modules
    assert ours <= LAW_MAY_IMPORT_ZENFORM, ours - LAW_MAY_IMPORT_ZENFORM


@pytest.mark.parametrize("base", ["errors.py", "progress.py"])
def test_experiments_base_modules_import_no_role(base):
    roles = {*EXPERIMENTS_LAYERS, *EXPERIMENTS_TOP}
    modules = [m for _, m in imported((ROOT / "experiments" / base).read_text())]
    assert [m for m in modules if m.split(".")[:2] == ["zenform", "experiments"]
            and m.split(".")[2:3] and m.split(".")[2] in roles] == []  # fmt: skip


def test_zenform_is_importable_from_anywhere_and_the_bare_names_are_not(tmp_path):
    code = ("import importlib.util, json, zenform, zenform.agents.law as law\n"
            "print(json.dumps([law.__file__, zenform.__version__, callable(zenform.run_sim),"
            " [importlib.util.find_spec(n) is None for n in ('agents', 'world', 'transport',"
            " 'experiments')]]))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, check=True, timeout=120)  # fmt: skip
    path, version, run_sim, missing = json.loads(out.stdout)
    assert Path(path) == ROOT / "agents" / "law.py"
    assert version != "0+unknown" and run_sim
    assert missing == [True, True, True, True]
