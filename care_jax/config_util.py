"""One reader from configuration sections to the library's frozen dataclasses.

Every `X.from_config(cfg)` in care_jax goes through `dataclass_from`, so they all accept the same
inputs (None, an X, a mapping, an ml_collections ConfigDict, another dataclass) and all reject a
misspelt field the same way: a ValueError naming the class, the unknown keys and the valid ones.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Iterable, Mapping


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
