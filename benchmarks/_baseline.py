"""The library's modules as they were before the compiled kernels (issue 17), for before/after
figures and for checking that results did not change.

``load("safety")`` imports ``src/sparc/safety.py`` of commit :data:`BASELINE` from this
repository's git history as ``sparc._baseline_safety``; each name it imported from a sibling
module is taken from wherever today's package keeps it (the package has been reorganised since;
the helpers themselves did not change). Needs git and the repository's history.
"""

from __future__ import annotations

import ast
import importlib
import pkgutil
import subprocess
import sys
import types
from pathlib import Path

#: The last commit before the speed work: the numpy code the compiled kernels are checked against
#: (the path filter's answers to the last bit, the paper's social force to 1e-11, norms apart).
BASELINE = "e2a0568"
ROOT = Path(__file__).resolve().parents[1]


def load_or_none(module: str) -> types.ModuleType | None:
    """:func:`load`, or None where git or the commit is not there (a source archive, a shallow clone)."""
    try:
        return load(module)
    except (OSError, subprocess.CalledProcessError):
        return None


def load(module: str) -> types.ModuleType:
    """``sparc.<module>`` at :data:`BASELINE` (cached in ``sys.modules``)."""
    name = f"sparc._baseline_{module}"
    if name in sys.modules:
        return sys.modules[name]
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{BASELINE}:src/sparc/{module}.py"],
                            capture_output=True, text=True, check=True).stdout
    mod = types.ModuleType(name)
    mod.__package__, mod.__file__ = "sparc", f"<{BASELINE}:src/sparc/{module}.py>"
    mod.__dict__["__baseline_where"] = _where
    sys.modules[name] = mod  # dataclasses look their module up while the class body runs
    try:
        exec(compile(_today(ast.parse(source)), mod.__file__, "exec"), mod.__dict__)
    except BaseException:
        del sys.modules[name]
        raise
    return mod


def _where(name: str, old: str):
    """Today's home of what ``sparc.<old>`` exported as ``name``: that module if it still has it, else
    the first module of the package that does."""
    import sparc

    candidates = [f"sparc.{old}"] + [m.name for m in pkgutil.walk_packages(sparc.__path__, "sparc.")
                                     if not m.name.split(".")[-1].startswith("_baseline")]
    for candidate in candidates:
        try:
            module = importlib.import_module(candidate)
        except ImportError:
            continue
        if hasattr(module, name):
            return getattr(module, name)
    raise ImportError(f"no module of today's sparc has {name!r} (the baseline took it from sparc.{old})")


def _today(tree: ast.Module) -> ast.Module:
    """``from .old import a, b`` -> ``a = _where("a", "old")`` ... at every depth."""
    class Rewrite(ast.NodeTransformer):
        def visit_ImportFrom(self, node):
            if node.level != 1:
                return node
            return [ast.parse(f"{a.asname or a.name} = __baseline_where({a.name!r}, {node.module!r})").body[0]
                    for a in node.names]

    return ast.fix_missing_locations(Rewrite().visit(tree))
