"""Scenario configuration from the built-ins, TOML files and ``--set key=value`` overrides.

Layout of a config file (``cdqp/scenarios/paper.toml`` is the built-in ``paper``): the
top-level keys are the fields of :class:`~cdqp.sim.scenario.Scenario`; ``[params]``
holds :class:`~cdqp.Params` fields; ``[drag]`` has ``name`` (``zabat``,
``hussein_rakha``, ``quadratic``) and the model's fields; ``[idm]`` holds
:class:`~cdqp.sim.IDMParams` fields (used with ``nominal = "idm"``). A key left out
keeps its default. Overrides use dotted keys and TOML values (``params.v_min=22``,
``duration=60``, ``on_ramps=[100, 600]``); a value that is not valid TOML is taken as a
string (``form=continuous``).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .scenario import Scenario, scenario_from_dict, scenario_to_dict

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["BUILTIN_SCENARIOS", "apply_overrides", "load_scenario", "parse_override",
           "scenario_to_toml"]

#: names accepted instead of a file path
BUILTIN_SCENARIOS = ("paper", "paper2")


def _read_toml(text: str, origin: str) -> dict[str, Any]:
    from .._infra.toml import parse_toml

    return parse_toml(text, origin, "scenario")


def builtin_text(name: str) -> str:
    """The TOML text of built-in scenario ``name``."""
    if name not in BUILTIN_SCENARIOS:
        raise ConfigError("scenario", name, f"unknown built-in; known: {list(BUILTIN_SCENARIOS)}")
    return (resources.files("cdqp") / "scenarios" / f"{name}.toml").read_text("utf-8")


def parse_override(item: str) -> tuple[list[str], Any]:
    """Split ``"a.b=value"`` into ``(["a", "b"], parsed value)``.

    Raises
    ------
    ConfigError
        If there is no ``=`` or the key is empty.
    """
    if "=" not in item:
        raise ConfigError("--set", item, "must look like key=value (e.g. params.v_min=22)")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError("--set", item, "has an empty key")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # bare word: a string
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply ``key=value`` overrides to a nested config dict (returns a new dict)."""
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in data.items()}
    for item in overrides:
        path, value = parse_override(item)
        node = out
        for part in path[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif not isinstance(child, dict):
                raise ConfigError(".".join(path), value, f"'{part}' is not a table")
            node = child
        node[path[-1]] = value
    return out


def load_scenario(source: str | Path | Mapping[str, Any] = "paper",
                  overrides: Iterable[str] = ()) -> Scenario:
    """Resolve a scenario from a built-in name, a TOML path or a dict, plus overrides.

    Parameters
    ----------
    source : str, Path or mapping
        ``"paper"``, a path to a ``.toml`` file, or an already-parsed dict.
    overrides : iterable of str
        ``key=value`` items applied in order (later wins).

    Returns
    -------
    Scenario

    Raises
    ------
    ConfigError
        On a missing file, invalid TOML, an unknown key, a wrong type or an impossible
        value (naming the key, the value and the rule) — before anything runs.
    """
    if isinstance(source, Mapping):
        data = dict(source)
    elif isinstance(source, str) and source in BUILTIN_SCENARIOS:
        data = _read_toml(builtin_text(source), f"scenario '{source}'")
    elif not isinstance(source, str | Path):
        raise ConfigError("scenario", repr(source), "must be a built-in name "
                          f"({list(BUILTIN_SCENARIOS)}), a TOML path or a mapping")
    else:
        path = Path(source)
        if not path.is_file():
            raise ConfigError("scenario", str(source), "is neither a built-in "
                              f"({list(BUILTIN_SCENARIOS)}) nor an existing TOML file")
        from .._infra.toml import read_toml

        data = read_toml(path, "scenario")
    data = apply_overrides(data, overrides)
    return scenario_from_dict(data)


def scenario_to_toml(scenario: Scenario, extra: Mapping[str, Any] | None = None) -> str:
    """The fully resolved scenario as TOML text (``config.toml`` of a run).

    ``extra`` (e.g. ``{"seed": 0}``) is written as leading ``#`` comments, so the file
    stays loadable by :func:`load_scenario` and reproduces the run with ``--seed``.
    """
    import tomli_w

    data = scenario_to_dict(scenario)
    text = tomli_w.dumps(data)
    if extra:
        text = "# " + tomli_w.dumps(dict(extra)).strip().replace("\n", "\n# ") + "\n" + text
    return text
