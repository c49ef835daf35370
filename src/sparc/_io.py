"""Atomic file writes, checksummed files, and the JSON descriptions stored files are keyed on."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import os
import pickle
import sys
import tempfile
import types
from pathlib import Path

import numpy as np

from sparc.errors import FileFormatError

RESULTS_VERSION = 2  # 2: study configs hold fit: FitConfig, one seed (fit.seed)

__all__ = ["write_results", "read_results", "atomic_write_bytes", "atomic_write_text", "write_json", "write_checked",
           "read_checked", "write_checked_json", "read_checked_json", "describe", "differences", "parameters",
           "class_parameters", "digest", "sources_digest"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename: never a half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    """Atomic write of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path, obj) -> Path:
    """Atomic write of ``obj`` as indented JSON."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_checked(path, kind: str, version: int, payload: bytes) -> Path:
    """Write ``payload`` behind a header line ``SPARC <kind> <version> <sha256>``."""
    digest = hashlib.sha256(payload).hexdigest()
    return atomic_write_bytes(path, f"SPARC {kind} {version} {digest}\n".encode() + payload)


def read_checked(path, kind: str, version: int) -> bytes:
    """Read a file written by :func:`write_checked`, refusing a wrong kind, version or checksum."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{kind} file not found: {path}") from None
    except IsADirectoryError:
        raise FileFormatError(f"{path} is a directory, not a SPARC {kind} file") from None
    header, sep, payload = data.partition(b"\n")
    parts = header.decode("ascii", errors="replace").split(" ")
    if not sep or len(parts) != 4 or parts[0] != "SPARC" or parts[1] != kind:
        raise FileFormatError(f"{path} is not a SPARC {kind} file (header {header[:60]!r})")
    if parts[2] != str(version):
        raise FileFormatError(f"{path} has {kind} format version {parts[2]}; this SPARC reads version {version}")
    if hashlib.sha256(payload).hexdigest() != parts[3]:
        raise FileFormatError(f"{path} is corrupt or truncated: its checksum does not match its content")
    return payload


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode("utf-8")


def write_checked_json(path, kind: str, version: int, content: dict) -> Path:
    """JSON file ``{"format", "version", "sha256", "content"}``; the digest covers ``content``."""
    return write_json(path, {"format": f"sparc-{kind}", "version": version,
                             "sha256": hashlib.sha256(_canonical(content)).hexdigest(), "content": content})


def _read_sparc_json(path, kind: str, version_key: str, version: int) -> tuple[Path, dict]:
    """A JSON object whose ``format`` is ``sparc-<kind>`` and whose ``version_key`` is ``version``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{kind} file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path} is not valid JSON (truncated or corrupt?): {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != f"sparc-{kind}":
        raise FileFormatError(f"{path} is not a SPARC {kind} file")
    if doc.get(version_key) != version:
        raise FileFormatError(f"{path} has {kind} format version {doc.get(version_key)}; this SPARC reads {version}")
    return path, doc


def read_checked_json(path, kind: str, version: int) -> dict:
    """Read a file written by :func:`write_checked_json`, refusing a wrong kind, version or checksum."""
    path, doc = _read_sparc_json(path, kind, "version", version)
    if hashlib.sha256(_canonical(doc.get("content"))).hexdigest() != doc.get("sha256"):
        raise FileFormatError(f"{path} is corrupt: its checksum does not match its content")
    return doc["content"]


def jsonable(obj):
    """``obj`` as it reads back from JSON (tuples become lists), for comparing stored configs."""
    return json.loads(json.dumps(obj))


def digest(content) -> str:
    """SHA-256 (hex) of ``content``'s canonical JSON (keys sorted): equal content, equal digest in any process."""
    return hashlib.sha256(_canonical(content)).hexdigest()


def _tensor_from(array):
    import torch

    return torch.from_numpy(array)


class _ContentPickler(pickle.Pickler):
    """Pickles tensors as their values, so equal states give equal bytes in any process, and
    collects in ``classes`` the classes of the objects it pickles that hold class-level parameters
    of your own (:func:`sparc._io.class_parameters`)."""

    def __init__(self, file):
        super().__init__(file)
        self.classes: set[type] = set()
        self._checked: set[type] = set()

    def reducer_override(self, obj):
        cls = type(obj)
        if cls not in self._checked:
            self._checked.add(cls)
            if class_parameters(cls):
                self.classes.add(cls)
        if cls.__module__.startswith("torch"):
            import torch

            if isinstance(obj, torch.Tensor):
                return _tensor_from, (obj.detach().cpu().numpy(),)
        return NotImplemented


def fingerprint(obj) -> str:
    """Digest of everything an object's behaviour depends on, the key of a stored result made
    with it (e.g. a controller's simulation shards): its pickled state and the class-level
    parameters (:func:`class_parameters`) of your own classes, of the object and of every object it
    holds (predictor, filter, system), the same in every process (tensors by value: plain
    pickling names a tensor's storage by its memory address)."""
    buf = io.BytesIO()
    pickler = _ContentPickler(buf)
    pickler.dump(obj)
    classes = sorted(pickler.classes, key=lambda c: (c.__module__, c.__qualname__))
    pickler.dump(digest([(c.__module__, c.__qualname__, describe(class_parameters(c))) for c in classes]))
    return hashlib.sha256(buf.getvalue()).hexdigest()


_PACKAGE = Path(__file__).resolve().parent


def sources_digest(root: Path = _PACKAGE) -> str:
    """SHA-256 over the relative path and the bytes of every ``*.py`` file under ``root`` (by
    default the package's sources): the library code a stored result was made by. Recomputed when
    a file's size or time stamp changes (an edit in a long-lived session); for a package imported
    from a zip archive, the digest of the archive."""
    stamps = []
    for path, name in _source_files(root):
        stat = path.stat()
        stamps.append((path, name, stat.st_mtime_ns, stat.st_size))
    return _digest_of(tuple(stamps))


@functools.lru_cache(maxsize=None)
def _source_files(root: Path) -> tuple[tuple[Path, str], ...]:
    """``(path, name)`` of the ``*.py`` files under ``root``, ``__pycache__`` skipped, or of the zip
    archive ``root`` lies in."""
    if not root.is_dir():  # in an archive, or frozen into an executable (no sources: one digest)
        archive = next((p for p in root.parents if p.is_file()), None)
        return () if archive is None else ((archive, archive.name),)
    files = []
    for directory, subdirectories, names in os.walk(root):
        subdirectories[:] = sorted(d for d in subdirectories if d != "__pycache__")
        files += [Path(directory, n) for n in names if n.endswith(".py")]
    return tuple((path, path.relative_to(root).as_posix()) for path in sorted(files))


@functools.lru_cache(maxsize=8)
def _digest_of(stamps: tuple) -> str:
    digest = hashlib.sha256()
    for path, name, _, _ in stamps:
        digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


#: packages whose classes are not "yours": this one, Python's standard library and the libraries
#: SPARC's objects build on
_LIBRARY_MODULES = frozenset(("sparc", "numpy", "torch", "numba", "daqp", *sys.stdlib_module_names))


def class_parameters(cls: type) -> dict:
    """Data attributes that the classes of ``cls``'s MRO outside this package and the libraries it
    builds on define at class level (a user's ``sigma = 0.3``), base classes first; no methods,
    properties or ``_private`` names."""
    out = {}
    for base in reversed(cls.__mro__):
        if base.__module__.partition(".")[0] in _LIBRARY_MODULES:
            continue
        out.update({name: value for name, value in vars(base).items()
                    if not name.startswith("_") and not callable(value) and not hasattr(type(value), "__get__")})
    return out


def parameters(obj, _path: tuple = (), *, keep=None) -> dict:
    """Every parameter ``obj`` holds, described (:func:`describe`): :func:`class_parameters` of its
    class, overridden by its dataclass fields or, for other objects, its instance attributes; with
    ``keep``, only the names for which ``keep(name)`` is true (the others are not described)."""
    values = class_parameters(type(obj))
    if dataclasses.is_dataclass(obj):
        values.update({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    else:
        values.update(getattr(obj, "__dict__", {}))
    path = _path + (id(obj),)
    return {name: describe(value, path) for name, value in values.items() if keep is None or keep(name)}


def qualified_name(obj) -> str:
    """``module.qualname`` of a class or function, with the module it was defined in: for code of a
    script run as ``python script.py`` (module ``__main__``), the name another script imports it
    by (``script``; with ``python -m package.script``, ``package.script``), so that a fit saved by
    one script loads in another that imports the same class."""
    module = obj.__module__
    if module == "__main__":
        main = sys.modules.get("__main__")
        spec = getattr(main, "__spec__", None)
        if spec is not None and spec.name:
            module = spec.name
        elif getattr(main, "__file__", None):
            module = Path(main.__file__).stem
    return f"{module}.{obj.__qualname__}"


def describe(obj, _path: tuple = ()):
    """A JSON-serialisable description of ``obj`` with every parameter it holds, for keys and stored configs.

    ``None``, booleans, numbers and strings as they are; arrays and tensors as nested lists; lists,
    tuples and dicts item by item, sets sorted; an object with a ``to_dict`` method (scenarios, agent
    models) as its ``to_dict()``; a function or class by its qualified name; any other object as
    ``{"class": qualified name, **parameters(obj)}``, or, if it holds no attributes (a ``Path``, a
    ``timedelta``, a complex number), with its ``repr``. Code is named, not read: editing a
    method's body or a function's changes no description.

    >>> from sparc.models.vehicles import RoadVehicle1D
    >>> describe(RoadVehicle1D(speed_max=10.0))  # doctest: +NORMALIZE_WHITESPACE
    {'class': 'sparc.models.vehicles.RoadVehicle1D', 'speed_min': 0.0, 'speed_max': 10.0, 'state_dim': 1,
     'lane_y': 12.5}
    """
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    if type(obj).__module__.partition(".")[0] == "torch" and hasattr(obj, "detach"):
        return obj.detach().cpu().numpy().tolist()
    if id(obj) in _path:
        return "<cycle>"
    path = _path + (id(obj),)
    if isinstance(obj, (list, tuple)):
        return [describe(v, path) for v in obj]
    if isinstance(obj, dict):
        return {str(k): describe(v, path) for k, v in obj.items()}
    if isinstance(obj, (set, frozenset)):
        return sorted((describe(v, path) for v in obj), key=_canonical)
    if isinstance(obj, (type, types.FunctionType, types.BuiltinFunctionType, types.MethodType)):
        return qualified_name(obj)
    if callable(getattr(obj, "to_dict", None)):
        return jsonable(obj.to_dict())
    described = {"class": qualified_name(type(obj)), **parameters(obj, _path)}
    if len(described) == 1 and not hasattr(obj, "__dict__") and type(obj).__repr__ is not object.__repr__:
        described["repr"] = repr(obj)
    return described


def write_results(path, results: dict) -> Path:
    """Write a results document with ``format``, ``format_version`` and a ``sha256`` of the rest."""
    doc = {k: v for k, v in results.items() if k != "sha256"}
    doc.update(format="sparc-results", format_version=RESULTS_VERSION)
    doc["sha256"] = hashlib.sha256(_canonical(doc)).hexdigest()
    return write_json(path, doc)


def read_results(path) -> dict:
    """Read a results document, refusing a truncated, corrupt or foreign one."""
    path, doc = _read_sparc_json(path, "results", "format_version", RESULTS_VERSION)
    body = {k: v for k, v in doc.items() if k != "sha256"}
    if hashlib.sha256(_canonical(body)).hexdigest() != doc.get("sha256"):
        raise FileFormatError(f"{path} is corrupt: its checksum does not match its content")
    return doc


def differences(stored: dict, given: dict, prefix: str = "") -> list[tuple[str, object, object]]:
    """``(dotted key, stored value, given value)`` wherever two nested configs differ, keys sorted."""
    out = []
    for k in sorted(set(stored) | set(given)):
        a, b = stored.get(k), given.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append((f"{prefix}{k}", a, b))
    return out
