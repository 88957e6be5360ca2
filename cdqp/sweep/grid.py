"""Sweep grid files: a base scenario, fixed overrides, axes with value lists, seeds.

Layout (``examples/sweep_grid.toml``)::

    [sweep]
    name = "inflow"            # optional label
    base = "paper"             # built-in name or a scenario TOML (relative to this file)
    seeds = [0, 1, 2]          # non-negative integers

    [set]                      # overrides applied to every run (optional)
    duration = 60.0

    [axes]                     # every combination of these values is run, per seed
    interarrival = [[0.5, 1.5], [1.0, 3.0]]
    "params.v_min" = [18.0, 20.0]
    "drag.name" = ["zabat", "hussein_rakha"]

Keys in ``[set]`` and ``[axes]`` are the override keys of :func:`cdqp.sim.load_scenario`
(dotted, or nested tables: ``[axes.params] v_min = [...]`` is ``params.v_min``). A key
must name a scenario field, or a ``params.*``, ``drag.*``, ``idm.*`` or
``uncertainty.*`` field; whether a *value* is valid is checked when the run runs, so one
impossible value fails its runs
(recorded, with the error) and not the sweep. Setting ``drag.name`` starts that run's
drag table afresh (the other model's fields do not carry over).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from ..errors import ConfigError

__all__ = ["Grid", "RunSpec", "load_grid", "resolve_run"]

_SECTIONS = ("sweep", "set", "axes")
_SWEEP_KEYS = ("name", "base", "seeds")
#: the most runs one grid may have
MAX_RUNS = 1e6


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: the base scenario dict, its overrides and the seed.

    Attributes
    ----------
    run_id : str
        First 16 hex digits of the SHA-256 of the canonical JSON of
        ``(base, overrides, seed)`` — the name of the run's result file.
    base : dict
        The resolved base scenario (TOML layout, :func:`cdqp.sim.scenario.scenario_to_dict`).
    overrides : dict of str -> value
        Dotted key -> value: ``[set]`` then this run's axis values.
    axes : dict of str -> value
        This run's axis values only (the columns that vary).
    seed : int
    """

    run_id: str
    base: dict[str, Any]
    overrides: dict[str, Any]
    axes: dict[str, Any]
    seed: int


@dataclass(frozen=True)
class Grid:
    """A parsed sweep grid (see the module docstring for the file layout).

    Attributes
    ----------
    name : str
    base : dict
        The resolved base scenario (TOML layout), without ``[set]`` (base plus ``[set]``
        is validated once when the grid is loaded).
    fixed : dict of str -> value
        The ``[set]`` overrides (dotted keys).
    axes : dict of str -> list
        Axis key -> values, in file order.
    seeds : tuple of int
    source : str
        Where the grid came from (path or ``"<mapping>"``).
    """

    name: str
    base: dict[str, Any]
    fixed: dict[str, Any]
    axes: dict[str, list[Any]]
    seeds: tuple[int, ...]
    source: str = "<mapping>"

    def runs(self) -> list[RunSpec]:
        """Every run: the Cartesian product of the axes (file order) times the seeds."""
        keys = list(self.axes)
        out = []
        for combo in itertools.product(*(self.axes[k] for k in keys)):
            axes = dict(zip(keys, combo, strict=True))
            overrides = {**self.fixed, **axes}
            for seed in self.seeds:
                out.append(RunSpec(run_id=run_hash(self.base, overrides, seed),
                                   base=self.base, overrides=overrides, axes=axes,
                                   seed=seed))
        return out

    def __len__(self) -> int:
        n = len(self.seeds)
        for values in self.axes.values():
            n *= len(values)
        return n


def run_hash(base: Mapping[str, Any], overrides: Mapping[str, Any], seed: int) -> str:
    """The run id: 16 hex digits of SHA-256 over the canonical JSON of the run's config
    and the cdqp version (a new version does not reuse an older one's results)."""
    from .. import __version__

    blob = json.dumps({"base": base, "overrides": dict(sorted(overrides.items())),
                       "seed": seed, "cdqp": __version__}, sort_keys=True,
                      separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _check_key(section: str, key: str, value: Any) -> None:
    """A key must name a scenario field, or a field of one of its tables (``params``,
    ``drag``, ``idm``, ``uncertainty``)."""
    from ..params import Params
    from ..sim.scenario import Scenario

    parts = key.split(".")
    top = {f.name for f in fields(Scenario)}
    where = f"{section}.{key}"
    if parts[0] not in top:
        raise ConfigError(where, value, f"unknown scenario key '{parts[0]}'; known: "
                          f"{sorted(top)}")
    if parts[0] == "params":
        names = set(Params.__dataclass_fields__)
        if len(parts) != 2 or parts[1] not in names:
            raise ConfigError(where, value, f"must be params.<field> with a field of "
                              f"{sorted(names)}")
    elif parts[0] == "drag":
        if len(parts) != 2:
            raise ConfigError(where, value, "must be drag.name or drag.<model field>")
    elif parts[0] in ("uncertainty", "idm"):
        from ..sim.imperfections import SimUncertainty
        from ..sim.scenario import IDMParams

        table = SimUncertainty if parts[0] == "uncertainty" else IDMParams
        names = {f.name for f in fields(table)}
        if len(parts) != 2 or parts[1] not in names:
            raise ConfigError(where, value, f"must be {parts[0]}.<field> with a field of "
                              f"{sorted(names)}")
    elif len(parts) != 1:
        raise ConfigError(where, value, f"'{parts[0]}' is not a table")


def _set_path(data: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value


def apply_run_overrides(base: Mapping[str, Any], overrides: Mapping[str, Any]
                        ) -> dict[str, Any]:
    """The scenario dict of a run: ``base`` with ``overrides`` (dotted keys) applied.

    ``drag.name`` is applied first and, when it changes the model, drops the base
    model's fields (only this run's ``drag.*`` overrides go with the new model).
    """
    data = json.loads(json.dumps(dict(base)))  # deep copy of a JSON-able dict
    new_drag = overrides.get("drag.name")
    if new_drag is not None and new_drag != data.get("drag", {}).get("name"):
        data["drag"] = {"name": new_drag}
    for key, value in overrides.items():
        if key != "drag.name":
            _set_path(data, key, value)
    return data


def resolve_run(spec: RunSpec):
    """The validated :class:`~cdqp.sim.Scenario` of ``spec`` (raises ConfigError)."""
    from ..sim import load_scenario

    return load_scenario(apply_run_overrides(spec.base, spec.overrides))


def load_grid(source: str | Path | Mapping[str, Any]) -> Grid:
    """Read and check a sweep grid (path to a TOML file, or the parsed mapping).

    Parameters
    ----------
    source : path or mapping
        The grid file; a relative ``sweep.base`` path is taken relative to the file.

    Returns
    -------
    Grid

    Raises
    ------
    ConfigError
        On a missing file, invalid TOML, an unknown section or key, seeds that are not
        a non-empty list of distinct non-negative integers, an axis whose values are
        not a non-empty list, a key both fixed and an axis, or a base scenario (with
        ``[set]``) that is itself invalid — naming the key.
    """
    from ..sim import load_scenario
    from ..sim.config import BUILTIN_SCENARIOS
    from ..sim.scenario import scenario_to_dict

    origin = "<mapping>"
    root = Path.cwd()
    if isinstance(source, Mapping):
        data = dict(source)
    else:
        path = Path(source)
        if not path.is_file():
            raise ConfigError("grid", str(source), "no such file")
        origin, root = str(path), path.parent
        from .._infra.toml import read_toml

        data = read_toml(path, "grid")
    for key in data:
        if key not in _SECTIONS:
            raise ConfigError(key, data[key], f"unknown grid section; known: {list(_SECTIONS)}")
    sweep = data.get("sweep")
    if not isinstance(sweep, Mapping):
        raise ConfigError("sweep", sweep, "the grid needs a [sweep] table with base and seeds")
    for key in sweep:
        if key not in _SWEEP_KEYS:
            raise ConfigError(f"sweep.{key}", sweep[key],
                              f"unknown key; known: {list(_SWEEP_KEYS)}")
    name = sweep.get("name", Path(origin).stem if origin != "<mapping>" else "sweep")
    if not isinstance(name, str) or not name:
        raise ConfigError("sweep.name", name, "must be a non-empty string")
    base_src = sweep.get("base", "paper")
    if not isinstance(base_src, str) or not base_src:
        raise ConfigError("sweep.base", base_src, "must be a built-in scenario name "
                          f"({list(BUILTIN_SCENARIOS)}) or a path to a scenario TOML")
    if base_src not in BUILTIN_SCENARIOS:
        p = Path(base_src)
        base_src = str(p if p.is_absolute() else root / p)
    seeds = sweep.get("seeds")
    if (not isinstance(seeds, list) or not seeds
            or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds)
            or len(set(seeds)) != len(seeds)):
        raise ConfigError("sweep.seeds", seeds,
                          "must be a non-empty list of distinct non-negative integers")
    fixed_t = data.get("set", {})
    axes_t = data.get("axes", {})
    for sec, table in (("set", fixed_t), ("axes", axes_t)):
        if not isinstance(table, Mapping):
            raise ConfigError(sec, table, "must be a table")
    fixed = _flatten(fixed_t)
    axes = _flatten(axes_t)
    for key, value in fixed.items():
        _check_key("set", key, value)
    for key, values in axes.items():
        _check_key("axes", key, values)
        if not isinstance(values, list) or not values:
            raise ConfigError(f"axes.{key}", values, "must be a non-empty list of values")
        if key in fixed:
            raise ConfigError(f"axes.{key}", values, "is also set in [set]; keep one")
        for v in values:
            if not isinstance(v, int | float | str | bool | list):
                raise ConfigError(f"axes.{key}", v, "values must be numbers, strings, "
                                  "booleans or lists (not TOML dates or tables)")
    n_runs = len(seeds)
    for values in axes.values():
        n_runs *= len(values)
    if n_runs > MAX_RUNS:
        raise ConfigError("axes", {k: len(v) for k, v in axes.items()},
                          f"with {len(seeds)} seeds make {n_runs:.3g} runs; at most "
                          f"{MAX_RUNS:.0e} in one grid")
    try:
        base_sc = load_scenario(base_src)
        base = scenario_to_dict(base_sc)
        if base_sc.initial_speed == (base_sc.params.v_min, base_sc.params.v_max):
            # the default (the speed bounds): leave it to follow a run's own params.v_min
            # and v_max, as `cdqp simulate --set params.v_min=...` does
            base.pop("initial_speed", None)
        base_fixed = apply_run_overrides(base, fixed)
        load_scenario(base_fixed)
    except ConfigError as exc:
        raise ConfigError(f"sweep.base/set: {exc.field}", exc.value, exc.rule) from None
    # every axis value on its own, up front (not a run that fails an hour in)
    for key, values in axes.items():
        for v in values:
            try:
                load_scenario(apply_run_overrides(base_fixed, {key: v}))
            except ConfigError as exc:
                raise ConfigError(f"axes.{key}", v, f"{exc.field}={exc.value!r}: "
                                  f"{exc.rule}") from None
    return Grid(name=name, base=base, fixed=fixed, axes=axes, seeds=tuple(seeds),
                source=origin)
