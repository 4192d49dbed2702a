"""One reader from configuration sections to the library's frozen dataclasses.

Every `X.from_config(cfg)` in care_jax goes through `dataclass_from`, so they all accept the same
inputs (None, an X, a mapping, an ml_collections ConfigDict, another dataclass) and all reject a
misspelt field the same way: a ValueError naming the class, the unknown keys and the valid ones.
Also: `FieldChecks` (the range checks of a section's __post_init__, raising ConfigError), `section`
(a ConfigDict of a dataclass's defaults: how the config sections are built) and `load_config`
(the one reader of a config file or preset name).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import ml_collections


def as_dict(cfg: Any) -> dict:
    """A plain (shallow) dict of a ConfigDict / mapping / dataclass; None -> {}."""
    if cfg is None:
        return {}
    if hasattr(cfg, "to_dict"):
        return dict(cfg.to_dict())
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, Mapping):
        return dict(cfg)
    raise TypeError(f"expected a mapping, ConfigDict or dataclass as a config section, got {type(cfg).__name__}")


def dataclass_from(cls, cfg: Any, *, ignore: Iterable[str] = (), convert: Callable | None = None,
                   nested: Mapping[str, type] | None = None):
    """`cls` from None (defaults), an instance (returned as is) or a section with a subset of its fields.

    ignore:  keys that share the section but are read elsewhere (dropped, not an error);
    convert: applied to every value (e.g. float);
    nested:  {field: dataclass} for fields given as mappings (built with the same rules; lists in
             them become tuples, as frozen dataclasses need hashable values)."""
    if isinstance(cfg, cls):
        return cfg
    d = as_dict(cfg)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = set(d) - set(names) - set(ignore)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}; expected a subset of {sorted(names)}")
    out = {}
    for k in names:
        if k not in d:
            continue
        v = d[k]
        if nested and k in nested and not isinstance(v, nested[k]):
            sub = {kk: tuple(vv) if isinstance(vv, list) else vv for kk, vv in as_dict(v).items()}
            try:
                v = dataclass_from(nested[k], sub)
            except ValueError as e:
                raise ValueError(f"{cls.__name__}.{k}: {e}") from None
        elif convert is not None:
            v = convert(v)
        out[k] = v
    return cls(**out)


# ---------------------------------------------------------------------------------------------
# validation of a config section (the dataclasses' __post_init__)
# ---------------------------------------------------------------------------------------------


class ConfigError(ValueError):
    """A config field holds an impossible value (the message names the field and what is expected)."""


def is_number(x: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


class FieldChecks:
    """Collects the problems of one config section; `done()` raises one ConfigError naming them all.

        checks = FieldChecks("train", self)
        checks.need(self.lr > 0, "lr", "a finite number > 0")   # -> "train.lr=-0.001: expected ..."
        checks.done()
    """

    def __init__(self, section: str, obj: Any):
        self.section, self.obj, self.problems = section, obj, []

    def need(self, ok: bool, name: str, expected: str) -> None:
        if not ok:
            self.problems.append(f"{self.section}.{name}={getattr(self.obj, name)!r}: expected {expected}")

    def done(self) -> None:
        if self.problems:
            raise ConfigError("; ".join(self.problems))


def section(cls, only: Iterable[str] | None = None) -> ml_collections.ConfigDict:
    """The config section of dataclass `cls`: its defaults (all fields, or those in `only`)."""
    d = dataclasses.asdict(cls())
    if only is not None:
        d = {k: d[k] for k in only}
    return ml_collections.ConfigDict(d)


# ---------------------------------------------------------------------------------------------
# reading a config: a file `path.py[:arg]` or a preset name `variant[:preset]`
# ---------------------------------------------------------------------------------------------

PRESETS_FILE = Path(__file__).with_name("presets.py")  # get_config("care:smoke") there reads a preset name


def load_config(spec: str) -> ml_collections.ConfigDict:
    """THE config reader of train, eval and the dataset builder:

    * a file `path.py[:arg]` with a `get_config([arg])` (e.g. `configs/care.py:smoke`);
    * a preset name `variant[:preset]` (e.g. `care:smoke`; care_jax.presets), which works from any
      directory (an installed care_jax has no configs/ folder).
    Raises ConfigError for a missing file; get_config's own errors (an unknown variant or preset)
    pass through."""
    path, sep, arg = spec.partition(":")
    if not (path.endswith(".py") or Path(path).is_file()):  # a preset name
        if not path.replace("_", "").isalnum():
            raise ConfigError(f"--config {spec!r}: expected a config file 'path.py[:preset]' or a preset name "
                              "'variant[:preset]' such as 'care:smoke'")
        path, sep, arg = str(PRESETS_FILE), ":", spec
    if not Path(path).is_file():
        raise ConfigError(f"config file {path!r} not found (working directory {Path.cwd()}); give a file with "
                          "get_config(), or a preset name such as 'care' or 'care:smoke'")
    module_spec = importlib.util.spec_from_file_location(f"care_jax_config_{Path(path).stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    config = module.get_config(arg) if sep else module.get_config()
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"{path}: get_config() returned a {type(config).__name__}, not an ml_collections.ConfigDict")
    return config
