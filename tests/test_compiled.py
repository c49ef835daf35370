"""The compiled kernels' cache (sparc._compiled): stamped with a digest of every source file, so a
change to a function compiled into another module's kernel misses the cache."""

import importlib
import inspect
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numba
import pytest

from sparc import _compiled, _io

PKG = Path(_compiled.__file__).parent


def _copy_package(tmp_path: Path) -> Path:
    root = tmp_path / "site"
    shutil.copytree(PKG, root / "sparc", ignore=shutil.ignore_patterns("__pycache__"))
    return root


def test_the_digest_changes_with_any_file_and_only_then(tmp_path):
    root = _copy_package(tmp_path) / "sparc"

    def fresh():  # as a new process computes it (the file list is kept for the process's life)
        _io._source_files.cache_clear()
        return _io.sources_digest(root)

    before = fresh()
    assert fresh() == before == _io.sources_digest(root)
    (root / "__pycache__").mkdir()
    (root / "__pycache__" / "x.py").write_bytes(b"cache files are not sources")
    assert fresh() == before
    edited = root / "models" / "vehicles.py"
    edited.write_text(edited.read_text() + "\n")
    assert _io.sources_digest(root) != before  # an edit within a session is seen at once
    edited.write_text(edited.read_text()[:-1])
    assert _io.sources_digest(root) == before
    (root / "extra.py").write_text("")
    added = fresh()
    assert added != before
    (root / "extra.py").rename(root / "models" / "extra.py")  # a path is part of the digest
    assert fresh() not in (before, added)


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="NUMBA_DISABLE_JIT=1: no kernels, plain functions")
@pytest.mark.parametrize("module", ["sparc._numerics", "sparc.regions", "sparc.safety", "sparc.metrics",
                                    "sparc.prediction", "sparc.data", "sparc.scenarios",
                                    "sparc.models.social_force", "sparc.models.pedestrians"])
def test_every_kernel_is_stamped_with_the_package_digest(module):
    dispatchers = [f for _, f in inspect.getmembers(importlib.import_module(module))
                   if hasattr(f, "py_func") and f.py_func.__module__ == module]
    assert dispatchers, f"{module} has no kernels"
    for dispatcher in dispatchers:
        assert dispatcher._cache._cache_file._source_stamp[1] == _io.sources_digest(), dispatcher


_PROBE = """
import json, sys
from sparc._compiled import kernel
from sparc._numerics import clip

@kernel
def clipped_twice(x):
    return 2.0 * clip(x, 0.0, 1.0)

value = clipped_twice(5.0)
print(json.dumps({"value": value, "hits": sum(clipped_twice.stats.cache_hits.values()),
                  "misses": sum(clipped_twice.stats.cache_misses.values())}))
"""


def test_a_kernel_recompiles_when_a_function_it_calls_from_another_module_changes(tmp_path):
    """numba's own cache would answer 2.0 after the edit: it stamps a kernel with its own file only."""
    root = _copy_package(tmp_path)
    (root / "probe.py").write_text(_PROBE)

    def run() -> dict:
        out = subprocess.run([sys.executable, "probe.py"], cwd=root, capture_output=True, text=True, timeout=300,
                             env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    assert run() == {"value": 2.0, "hits": 0, "misses": 1}  # compiled and cached
    assert run() == {"value": 2.0, "hits": 1, "misses": 0}  # loaded from the cache
    numerics = root / "sparc" / "_numerics.py"
    text = numerics.read_text()
    line = "    return x if x < upper or math.isnan(x) else upper\n"
    assert line in text
    numerics.write_text(text.replace(line, "    return x if x < upper or math.isnan(x) else upper + 1.0\n"))
    assert run() == {"value": 4.0, "hits": 0, "misses": 1}
