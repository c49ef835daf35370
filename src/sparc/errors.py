"""The errors SPARC raises: one family under :class:`SPARCError`, each also a builtin, so callers
may catch either (``except ValueError`` still catches a bad value, ``except TypeError`` a wrong type).

* :class:`ConfigError` (ValueError): a value, a setting or an input, out of range, not finite or
  not one of the choices; :class:`ConfigTypeError` (also TypeError): of the wrong type, or missing.
* :class:`ShapeError` (ValueError): an array of the wrong shape.
* :class:`FileFormatError` (ValueError): a file corrupt, truncated, of another format or setup.
* :class:`ConformanceError` (ValueError): a plug-in that broke its own contract.
* :class:`IncorrectOrderError` (RuntimeError): a staged object used out of order.
"""

from __future__ import annotations

__all__ = ["SPARCError", "ShapeError", "ConfigError", "ConfigTypeError", "FileFormatError", "IncorrectOrderError",
           "ConformanceError"]


class SPARCError(Exception):
    """Every error SPARC raises on purpose."""


class ShapeError(SPARCError, ValueError):
    """An array has the wrong shape."""


class ConfigError(SPARCError, ValueError):
    """A value (a setting or an input) is invalid or unknown: out of range, not finite, not a choice."""


class ConfigTypeError(ConfigError, TypeError):
    """A value is of the wrong type, or a required one is missing."""


class FileFormatError(SPARCError, ValueError):
    """A file is corrupt, truncated, of another format version, or for another setup."""


class IncorrectOrderError(SPARCError, RuntimeError):
    """A staged object (fit -> conformalize -> predict) was used out of order."""


class ConformanceError(SPARCError, ValueError):
    """A plug-in returned non-finite values or values inconsistent with its own contract."""
