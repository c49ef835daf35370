"""The package's shape: the core never imports the paper's models or the studies, no module uses
another's private names (the shared ``_io``, ``_validation``, ``_numerics`` and ``_compiled`` excepted),
every compiled kernel goes through ``sparc._compiled.kernel``, and PyTorch is imported only where the
MLP is."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).parents[1] / "src" / "sparc"
SHARED_PRIVATE = {"sparc._io", "sparc._validation", "sparc._numerics", "sparc._compiled"}
TORCH_MODULES = {"sparc.mlp", "sparc.coupled"}  # the networks
TRAINS = {"sparc.pipeline"}  # fits an MLP, so it loads PyTorch through sparc.mlp
ENTRY_POINTS = {"sparc.cli"}  # the command line dispatches to the studies


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        parts = path.relative_to(PKG.parent).with_suffix("").parts
        yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts), path


def _imports(name: str, path: Path):
    """``(module imported, names taken from it)`` for every import in the file, at any depth."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, ()
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([module] if module else []))
            yield module, tuple(a.name for a in node.names)


MODULES = dict(_modules())
CORE = [m for m in MODULES if not m.startswith(("sparc.models", "sparc.studies")) and m not in ENTRY_POINTS]


@pytest.mark.parametrize("module", CORE)
def test_core_never_imports_models_or_studies(module):
    bad = [m for m, _ in _imports(module, MODULES[module]) if m.startswith(("sparc.models", "sparc.studies"))]
    bad += [f"sparc.{n}" for m, names in _imports(module, MODULES[module]) if m == "sparc"
            for n in names if n in ("models", "studies")]
    assert not bad, f"{module} imports {bad}"


@pytest.mark.parametrize("module", sorted(set(MODULES) - {"sparc._compiled"}))
def test_kernels_are_compiled_through_the_package_stamped_cache(module):
    """numba's own ``njit(cache=True)`` would keep a kernel compiled with an older copy of a kernel
    it calls from another module (see :mod:`sparc._compiled`)."""
    assert "numba" not in {m.partition(".")[0] for m, _ in _imports(module, MODULES[module])}, (
        f"{module} imports numba: use sparc._compiled.kernel")


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_private_names_cross_modules(module):
    bad = [f"{m}.{n}" for m, names in _imports(module, MODULES[module])
           if m.startswith("sparc") and m != module and m not in SHARED_PRIVATE
           for n in names if n.startswith("_") and n != "__version__"]
    assert not bad, f"{module} imports private names {bad}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_pytorch_at_module_level_only_where_the_mlp_is(module):
    """Elsewhere PyTorch is imported inside the function that needs it (a checkpoint, a user's
    autodiff system), so importing the module does not load it."""
    tree = ast.parse(MODULES[module].read_text())
    top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    bad = [a.name for n in top if isinstance(n, ast.Import) for a in n.names if a.name.split(".")[0] == "torch"]
    bad += [n.module for n in top if isinstance(n, ast.ImportFrom) and (n.module or "").split(".")[0] == "torch"]
    assert module in TORCH_MODULES or not bad, f"{module} imports {bad} at module level"


def test_importing_the_core_loads_neither_pytorch_nor_matplotlib():
    core = " ".join(f"import {m};" for m in CORE if m not in TORCH_MODULES | TRAINS | {"sparc.wrappers"})
    code = f"import sys; {core} print(sorted(m for m in ('torch', 'matplotlib') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_errors_come_from_the_public_module():
    """Tests, examples and benchmarks take errors from sparc.errors, never from the private _validation."""
    root = Path(__file__).parents[1]
    files = [*root.glob("tests/*.py"), *root.glob("examples/*.py"), *root.glob("benchmarks/*.py")]
    bad = [p.name for p in files if p.name != Path(__file__).name and re.search(
        r"from sparc\._validation import[^\n]*(Error)", p.read_text())]
    assert not bad


def test_the_front_door_offers_the_pipeline_and_loads_no_pytorch_until_used():
    """``import sparc`` names every entry a user needs (fit, FitConfig, FittedSPARC, Runtime,
    ClosedLoopConfig, SafetyFilterWrapper, ...), each the object of its module; importing the
    package alone loads no PyTorch."""
    import sparc

    for name in ("fit", "FitConfig", "FittedSPARC", "Runtime", "ClosedLoopConfig", "SafetyFilterWrapper",
                 "SafetyFilter", "PathFilter", "TrainConfig", "SPARCError"):
        assert name in sparc.__all__, name
    for name in sparc.__all__:
        obj = getattr(sparc, name)
        assert name == "__version__" or obj.__module__.startswith("sparc."), name
    code = "import sys, sparc; print('torch' in sys.modules, 'matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False False"


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on.discard(component[-1])
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_import_circle_in_the_package():
    """No two modules import each other, directly or through others, at any depth (inside a
    function or under ``TYPE_CHECKING`` as well): the layers read one way. ``import sparc``'s lazy
    loader names modules by string and is no edge."""
    graph = {}
    for name, path in MODULES.items():
        imported = set()
        for module, names in _imports(name, path):
            imported |= {module} | {f"{module}.{n}" for n in names}
        graph[name] = {m for m in imported if m in MODULES and m not in (name, "sparc")}
    assert _cycles(graph) == []
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]  # the check itself


def _duplicate_blocks(root: Path) -> str:
    """pylint's ``duplicate-code`` report (R0801) on ``root``: blocks of six or more lines repeated,
    imports, docstrings and comments aside."""
    out = subprocess.run([sys.executable, "-m", "pylint", "--disable=all", "--enable=duplicate-code",
                          "--min-similarity-lines=6", "--ignore-imports=yes", "--ignore-docstrings=yes",
                          "--ignore-comments=yes", "--score=no", str(root)], capture_output=True, text=True)
    if out.returncode not in (0, 8):  # 8: a refactor message was issued
        raise RuntimeError(f"pylint failed ({out.returncode}): {out.stderr[-2000:]}")
    return out.stdout


def test_no_block_of_six_lines_is_repeated_in_the_package(tmp_path):
    """One concept, one place: no six lines written twice in ``src/sparc`` (the check finds a
    copy it is shown)."""
    assert "R0801" not in _duplicate_blocks(PKG), _duplicate_blocks(PKG)
    body = "".join(f"    total = total * {i} + x - {i}\n" for i in range(8))
    for name in ("a", "b"):
        (tmp_path / f"{name}.py").write_text(f"def {name}(x):\n    total = 0\n{body}    return total\n")
    assert "R0801" in _duplicate_blocks(tmp_path)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_checks_raise_the_projects_errors(module):
    """Every check raises an error of sparc.errors (each also a builtin), never a bare ValueError
    or TypeError: one family for callers to catch."""
    bare = [node.lineno for node in ast.walk(ast.parse(MODULES[module].read_text()))
            if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call)
            and isinstance(node.exc.func, ast.Name) and node.exc.func.id in ("ValueError", "TypeError")]
    assert not bare, f"{module} raises a bare ValueError/TypeError at lines {bare}"
