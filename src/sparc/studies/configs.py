"""The study configs' common ground: changes by field or dotted name, presets as changes, one ``to_dict``.

A study config is a frozen keyword-only dataclass that holds the core's configs as fields
(``fit: FitConfig`` holding ``train: TrainConfig``), so every value has one home and one name, the
same from the CLI (``--epochs`` sets ``fit.train.epochs``) and a sweep file to the stored results::

    config = PaperStudyConfig.default(episodes=2_000, **{"fit.train.epochs": 5, "fit.seed": 3})
    config.replace(**{"fit.horizon": 10}).fit.horizon  # 10

A preset is a classmethod ``preset(**changes)``: the dataclass defaults, then the preset's own
changes (a dict of dotted names, such as :data:`sparc.studies.paper.FULL_SCALE`), then ``changes``.
"""

from __future__ import annotations

import dataclasses

from sparc.errors import ConfigError
from sparc.scenarios import Scenario

__all__ = ["StudyConfig", "replace_nested"]


def replace_nested(config, changes: dict, *, prefix: str = ""):
    """``config`` (a dataclass) with ``changes``: field names or dotted names into nested
    dataclasses (``"fit.train.epochs"``); a field and names below it apply the field first. Every
    changed dataclass is rebuilt, so its checks run again. An unknown name is refused, naming the
    known ones."""
    names = [f.name for f in dataclasses.fields(config)]
    direct, nested = {}, {}
    for name, value in changes.items():
        head, _, rest = name.partition(".")
        if head not in names:
            raise ConfigError(f"unknown {type(config).__name__} key {prefix + name!r}; known keys"
                              f"{' of ' + prefix[:-1] if prefix else ''}: {', '.join(names)}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[head] = value
    for head, sub in nested.items():
        inner = direct.get(head, getattr(config, head))
        if not dataclasses.is_dataclass(inner):
            raise ConfigError(f"{prefix + head} holds no nested config ({type(inner).__name__}); got the keys "
                              f"{', '.join(prefix + head + '.' + k for k in sub)}")
        direct[head] = replace_nested(inner, sub, prefix=f"{prefix}{head}.")
    return dataclasses.replace(config, **direct)


class StudyConfig:
    """Base of the study configs: :meth:`replace` by field or dotted name, presets, :meth:`to_dict`."""

    @classmethod
    def _preset(cls, *steps: dict, changes: dict):
        """The defaults with each of ``steps`` (dicts of dotted names) and then ``changes`` applied in turn."""
        config = cls()
        for step in (*steps, changes):
            config = config.replace(**step)
        return config

    @classmethod
    def default(cls, **changes):
        """The dataclass defaults (minutes on 2 cores), with ``changes`` (:meth:`replace`)."""
        return cls._preset(changes=changes)

    def replace(self, **changes):
        """A copy with ``changes``: field names (``episodes=100``, ``fit=FitConfig(...)``) or dotted
        names into the nested configs (``**{"fit.train.epochs": 5}``); unknown names are refused
        (:func:`replace_nested`)."""
        return replace_nested(self, changes)

    def to_dict(self) -> dict:
        """Every field, nested configs as dicts and scenarios as their descriptions (:meth:`Scenario.to_dict`)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _plain(value):
    if isinstance(value, Scenario):
        return value.to_dict()
    return dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
