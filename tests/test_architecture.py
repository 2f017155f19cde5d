"""The packages' import graph: no cycles, layers ivrom ← reference ← experiments, no __import__.

The graph is read from the source with :mod:`ast`, every ``import`` statement counted, those
inside functions and ``if TYPE_CHECKING:`` blocks included: an import deferred into a function
still ties the two modules together, and a cycle through one only fails later, at run time.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: Lower layers first: a module may import its own layer and those before it.
LAYERS = ("ivrom", "reference", "experiments")
#: The one way up: the ``ivrom`` entry point dispatches to the other packages' commands, each
#: imported inside a function (ivrom/cli.py says why).
ENTRY_POINT_DISPATCH = {("ivrom.cli", "reference.cli"), ("ivrom.cli", "experiments.cli")}


def _modules() -> dict[str, Path]:
    out = {}
    for package in LAYERS:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _known(name: str) -> str | None:
    """The project module ``name`` is, or lies in (``ivrom.scene.Scene`` → ``ivrom.scene``)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, path: Path) -> list[tuple[str, bool]]:
    """The project modules ``module`` imports, each with whether at module level."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    top = {id(node) for node in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            # `from pkg import sub` imports the submodule pkg.sub where there is one.
            targets = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names
            ]
        else:
            continue
        for target in targets:
            found = _known(target)
            if found is not None and found != module:
                out.append((found, id(node) in top))
    return out


#: The one dynamic import: the model registry imports the modules its ``MODULES`` tuple names
#: (a literal, read here), so that a model is one file and one line; they join the graph.
REGISTRY_MODULE = "ivrom.models"


def _registered_models() -> list[str]:
    tree = ast.parse(MODULES[REGISTRY_MODULE].read_text())
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "MODULES":
            return [f"{REGISTRY_MODULE}.{x}" for x in ast.literal_eval(node.value)]
    raise AssertionError("ivrom/models/__init__.py has no literal MODULES tuple")


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}
GRAPH[REGISTRY_MODULE] += [(m, True) for m in _registered_models()]


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_graph_sees_deferred_imports():
    # A check on the checker: the entry point's dispatch is inside functions, and is seen.
    edges = {(t, top) for t, top in GRAPH["ivrom.cli"]}
    assert ("reference.cli", False) in edges and ("experiments.cli", False) in edges
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles():
    edges = {m: {t for t, _ in imports} for m, imports in GRAPH.items()}
    assert _cycles(edges) == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_layers_import_downwards_only(module):
    layer = LAYERS.index(module.split(".")[0])
    for target, top_level in GRAPH[module]:
        if LAYERS.index(target.split(".")[0]) <= layer:
            continue
        assert (module, target) in ENTRY_POINT_DISPATCH, f"{module} imports {target}"
        assert not top_level, f"{module} imports {target} at module level"


def _dynamic_imports(module: str) -> list[int]:
    out = []
    for node in ast.walk(ast.parse(MODULES[module].read_text())):
        if isinstance(node, ast.Call):
            f = node.func
            name = (
                f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            )
            if name in ("__import__", "import_module"):
                out.append(node.lineno)
    return out


@pytest.mark.parametrize("module", sorted(set(MODULES) - {REGISTRY_MODULE}))
def test_no_dynamic_imports(module):
    assert _dynamic_imports(module) == [], module


def test_the_model_registry_imports_exactly_the_model_files():
    # One call, over MODULES; and every model file in the package is named there (the record's
    # protocol, model.py, is none).
    assert len(_dynamic_imports(REGISTRY_MODULE)) == 1
    files = {p.stem for p in (ROOT / "ivrom" / "models").glob("*.py")} - {"__init__", "model"}
    assert sorted(m.rpartition(".")[2] for m in _registered_models()) == sorted(files)


def test_importing_the_cli_imports_neither_the_other_packages_nor_mitsuba():
    code = (
        "import sys, ivrom.cli; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'reference', 'experiments', "
        "'mitsuba', 'drjit'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_building_the_parser_does_not_import_mitsuba():
    # `ivrom --help` registers every command: none of their modules may pull in Mitsuba.
    code = (
        "import sys, ivrom.cli; ivrom.cli._parser(); "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'mitsuba', 'drjit'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# -- each command pays only for itself -----------------------------------------------------------
#: The libraries a command that renders nothing must not load (numba's kernels, SciPy, the ΔE
#: and plotting libraries, Mitsuba): together they were 3 s of every command's start-up.
HEAVY = ("numba", "scipy", "colour", "matplotlib", "mitsuba", "drjit")


@pytest.mark.parametrize("argv", [["--help"], ["scenes"], ["scene", "slab"], ["presets"]])
def test_commands_that_render_nothing_import_no_heavy_library(argv):
    code = (
        "import contextlib, io, sys\n"
        "from ivrom.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        f"    status = main({argv!r})\n"
        f"print(sorted({{m.split('.')[0] for m in sys.modules}} & {set(HEAVY)!r}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", argv


def test_importing_ivrom_imports_no_renderer_until_one_is_used():
    code = (
        "import sys, ivrom\n"
        "before = 'numba' in sys.modules or 'ivrom.render' in sys.modules\n"
        "from ivrom import render\n"
        "print(before, callable(render), 'ivrom.render' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True", "True"]


def test_the_render_attribute_stays_the_function_after_its_module_is_imported():
    code = (
        "import types, ivrom.render\n"
        "from ivrom import render\n"
        "import ivrom\n"
        "print(isinstance(render, types.FunctionType), ivrom.render is render)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]


def _subcommands(parser) -> dict:
    import argparse

    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a.help for a in sub._choices_actions}, sub.choices


def test_the_help_listed_without_importing_a_command_is_its_own():
    from ivrom.cli import COMMANDS, _parser

    helps, _ = _subcommands(_parser())
    for command in COMMANDS:
        assert helps[command.name] == command.help, command.name
    # Every command the packages register is in the table, in its order.
    listed = [c.name for c in COMMANDS]
    assert [n for n in helps if n in listed] == listed
    assert set(helps) - set(listed) == {"scenes", "presets", "scene", "render"}


@pytest.mark.parametrize(
    ("argv", "full", "alone"),
    [
        (["compare", "slab"], {"compare"}, {"converge", "cache"}),
        (["cache", "list"], {"reference", "cache"}, {"compare"}),
        (["plot", "dir"], {"sweep", "plot"}, {"regress"}),
        (["--help"], set(), {"compare", "reference"}),
    ],
)
def test_a_command_line_registers_its_own_command_in_full(argv, full, alone):
    from ivrom.cli import _parser

    _, parsers = _subcommands(_parser(argv))
    for name in full:
        # A registered command has arguments of its own beyond -h.
        assert len(parsers[name]._actions) > 1, name
    for name in alone:
        assert len(parsers[name]._actions) == 1, name


# -- function size ---------------------------------------------------------------------------------
MAX_FUNCTION_LINES = 100
MAX_PARAMETERS = 12


def _functions():
    # The whole tree: the packages and their tests.
    for package in (*LAYERS, "tests"):
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(), filename=str(path))
            for node in ast.walk(tree):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    a = node.args
                    params = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs)
                    params += (a.vararg is not None) + (a.kwarg is not None)
                    lines = node.end_lineno - node.lineno + 1
                    yield f"{path.relative_to(ROOT)}:{node.name}", lines, params


def test_no_function_over_the_limits():
    over = {
        name: (lines, params)
        for name, lines, params in _functions()
        if lines > MAX_FUNCTION_LINES or params > MAX_PARAMETERS
    }
    # No allow-list: a compiled kernel takes its many arrays in named tuples, as slab.py's do.
    assert not over, f"over {MAX_FUNCTION_LINES} lines or {MAX_PARAMETERS} parameters: {over}"


def test_the_size_check_sees_a_long_function():
    # A check on the checker: a function's lines run from its def to its last line.
    tree = ast.parse("def f(a, b, *c, d, **e):\n" + "    x = 1\n" * 120)
    node = tree.body[0]
    assert node.end_lineno - node.lineno + 1 == 121
    a = node.args
    assert len(a.args) + len(a.kwonlyargs) + (a.vararg is not None) + (a.kwarg is not None) == 5


# -- one place per model ---------------------------------------------------------------------------
#: Comparisons with a model's name outside ivrom/models/ that are not about a model: the name is
#: also a channel, a table and a renderer's name. Each entry is the comparison's exact source.
NOT_A_MODEL = {
    # The window's resampled indirect colour (a channel of the composite).
    ("ivrom/compositing.py", "'indirect' in vals"),
    # The scene format's [ivrom] table.
    ("ivrom/scene.py", "table == 'ivrom'"),
    ("ivrom/scene.py", "parts[0] == 'ivrom'"),
    # The bench's renderers: IVROM against its peers.
    ("experiments/performance/bench.py", "p['renderer'] == 'ivrom'"),
}


def _model_name_comparisons(source: str, names) -> list[tuple[int, str]]:
    """``(line, source)`` of each comparison (``==``, ``!=``, ``in``, ``not in``, …) one of whose
    operands is a string in ``names`` or a tuple, list or set holding one."""

    def literals(node) -> set:
        elts = node.elts if isinstance(node, ast.Tuple | ast.List | ast.Set) else [node]
        return {e.value for e in elts if isinstance(e, ast.Constant) and isinstance(e.value, str)}

    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Compare):
            found = set().union(*(literals(o) for o in (node.left, *node.comparators)))
            if found & set(names):
                out.append((node.lineno, ast.unparse(node)))
    return out


def test_no_model_is_told_apart_by_its_name_outside_the_registry():
    # The renderer, the scene format and experiments/ read a model's record (ivrom/models/):
    # a `model == "kniss"` or `model in ("direct", "ivrom")` elsewhere is a second registry.
    from ivrom.models import MODELS

    found = []
    for module, path in MODULES.items():
        if module.startswith("ivrom.models"):
            continue
        rel = str(path.relative_to(ROOT))
        for line, text in _model_name_comparisons(path.read_text(), MODELS):
            if (rel, text) not in NOT_A_MODEL:
                found.append(f"{rel}:{line}: {text}")
    assert not found, found


def test_the_model_name_check_sees_the_forms_it_forbids():
    # A check on the checker: the forms the registry replaced are found, a mere use is not.
    source = (
        "if model == 'kniss':\n    pass\n"
        "lit = model in ('direct', 'ivrom', 'oz')\n"
        "x = spec.indirect_model != 'oz'\n"
        "render(scene, 'kniss')\n"
    )
    found = _model_name_comparisons(source, ("kniss", "oz", "direct", "ivrom"))
    assert [line for line, _ in found] == [1, 3, 4]
