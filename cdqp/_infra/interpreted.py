"""Run numba-compiled code as plain Python: an *interpreted twin* of a set of modules.

A numba dispatcher keeps the Python function it compiles (``dispatcher.py_func``); the
functions :func:`numba.extending.register_jitable` marks are plain Python already. So
the compiled simulator can also run, unchanged, in the interpreter — what
``NUMBA_DISABLE_JIT=1`` does for a whole process, here for one call graph, beside the
compiled one, in the same process.

:func:`twin` copies each module of the call graph (a module is in it when a function of
it is reachable through the globals of the roots), and in each copy

* every numba dispatcher becomes its ``py_func`` re-bound to the copy's globals,
* every plain function defined in the module is re-bound the same way (so what it calls
  is the copy's, never a dispatcher that would compile),
* every reference to a module of the graph points at that module's copy,
* every reference to an object :data:`OVERRIDES` names gets its pure-Python equivalent.

The twin computes the same IEEE-754 operations in the same order as the compiled code
(numba compiles without fast-math: no reassociation, no contraction), so the results are
the same bit for bit; ``tests/test_interpreted.py`` checks that on every simulator mode,
down to the bytes of the written files. Run the twin inside :func:`compiled_semantics`, so that
numpy's scalars, like the compiled code, neither warn on ``inf - inf`` nor wrap an
integer overflow with a warning. What still differs is where Python raises and compiled
code does not: Python's ``math.exp`` and ``float ** float`` raise ``OverflowError``
where numba gives ``inf`` (an extreme drag model), ``math.sqrt`` of a negative raises
``ValueError`` where numba gives NaN, an out-of-bounds index raises ``IndexError``; and
numpy's ``0.0 / 0.0`` is NaN where numba raises ``ZeroDivisionError``.
:func:`cdqp.sim.simulate` undoes a chunk of periods that raised such an error and runs it
compiled (``engine="auto"``) or says so (``engine="interpreted"``).

Why: compiling the simulator takes 20-40 s on a first run, a paper run interpreted about
1.5 s (``docs/simulator.md``, "Engines").
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from typing import Any

__all__ = ["ENGINES", "OVERRIDES", "compiled_semantics", "tuple_setitem_python", "twin",
           "u01_python"]

#: how :func:`cdqp.sim.simulate` runs the fleet step (the results are the same bit for
#: bit): the numba kernel, its interpreted twin, or the one that is quicker to have
ENGINES = ("auto", "compiled", "interpreted")

_MASK64 = (1 << 64) - 1


def u01_python(seed: int, i: int, k: int, j: int) -> float:
    """:func:`cdqp.verify.zoh._u01` in Python integers (uint64 arithmetic is modulo
    ``2**64``; numpy scalars would warn on every wrap-around): the same splitmix64
    of the four integers, the same float in [0, 1)."""
    m = _MASK64
    z = ((int(seed) & m) * 0x9E3779B97F4A7C15) & m
    z ^= ((int(i) & m) * 0xBF58476D1CE4E5B9) & m
    z ^= ((int(k) & m) * 0x94D049BB133111EB) & m
    z ^= ((int(j) & m) * 0xD6E8FEB86659FD93) & m
    z = (z + 0x9E3779B97F4A7C15) & m
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
    z = z ^ (z >> 31)
    return float(z >> 11) * (1.0 / 9007199254740992.0)


def compiled_semantics() -> Any:
    """A context in which numpy scalar arithmetic behaves as numba's compiled code:
    overflow, underflow and invalid operations (``inf - inf``, ``0 * inf``) give their
    IEEE-754 results silently, and a finite number divided by zero raises (numba's
    default ``error_model="python"`` raises ``ZeroDivisionError``; numpy here
    ``FloatingPointError``). ``0 / 0`` is an invalid operation to numpy: NaN here, where
    numba raises."""
    import numpy as np

    return np.errstate(divide="raise", over="ignore", under="ignore", invalid="ignore")


def tuple_setitem_python(tup: tuple, index: int, value: Any) -> tuple:
    """numba's ``tuple_setitem`` intrinsic (a copy of ``tup`` with item ``index``
    replaced; compiled code only) in Python."""
    return (*tup[:index], value, *tup[index + 1:])


#: (module, name) of an object -> the pure-Python function the twin uses wherever the
#: graph refers to that object
OVERRIDES: dict[tuple[str, str], Callable[..., Any]] = {
    ("cdqp.verify.zoh", "_u01"): u01_python,
    ("numba.cpython.unsafe.tuple", "tuple_setitem"): tuple_setitem_python,
}

_TWINS: dict[tuple[str, ...], dict[str, types.ModuleType]] = {}


def _is_dispatcher(obj: Any) -> bool:
    return hasattr(obj, "py_func") and type(obj).__module__.startswith("numba")


def _module_of(obj: Any) -> str | None:
    """The cdqp module whose globals ``obj`` (a function or dispatcher) runs in."""
    fn = obj.py_func if _is_dispatcher(obj) else obj
    g = getattr(fn, "__globals__", None)
    if g is None:
        return None
    name = g.get("__name__")
    if isinstance(name, str) and name.split(".")[0] == "cdqp" and name in sys.modules \
            and vars(sys.modules[name]) is g:
        return name
    return None


def _graph(roots: tuple[str, ...]) -> list[str]:
    """The cdqp modules reachable from ``roots`` through module globals."""
    seen: list[str] = []
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.append(name)
        for val in vars(sys.modules[name]).values():
            if isinstance(val, types.ModuleType):
                if val.__name__.split(".")[0] == "cdqp":
                    todo.append(val.__name__)
            elif callable(val):
                mod = _module_of(val)
                if mod is not None:
                    todo.append(mod)
    return seen


def twin(*roots: str) -> dict[str, types.ModuleType]:
    """Interpreted copies of the modules ``roots`` and of every cdqp module they reach,
    by module name (built once per process and kept).

    Parameters
    ----------
    *roots : str
        Module names, e.g. ``"cdqp.sim._kernel"`` (imported already).

    Returns
    -------
    dict of str -> module
        ``twin("cdqp.sim._kernel")["cdqp.sim._kernel"].run_chunk`` runs the compiled
        simulator's :func:`~cdqp.sim._kernel.run_chunk` as Python.
    """
    key = tuple(sorted(roots))
    if key in _TWINS:
        return _TWINS[key]
    import importlib

    replace = {id(getattr(importlib.import_module(m), o)): fn
               for (m, o), fn in OVERRIDES.items()}
    names = _graph(key)
    copies = {n: types.ModuleType(n, vars(sys.modules[n]).get("__doc__")) for n in names}
    spaces = {n: vars(copies[n]) for n in names}
    made: dict[int, Any] = {}

    def rebind(obj: Any) -> Any:
        fn = obj.py_func if _is_dispatcher(obj) else obj
        home = _module_of(fn)
        if home is None or home not in spaces:
            return obj
        key_ = id(fn)
        if key_ not in made:
            new = types.FunctionType(fn.__code__, spaces[home], fn.__name__,
                                     fn.__defaults__, fn.__closure__)
            new.__kwdefaults__ = fn.__kwdefaults__
            new.__doc__ = fn.__doc__
            new.__qualname__ = fn.__qualname__
            new.__module__ = fn.__module__
            made[key_] = new
        return made[key_]

    for n in names:
        space = spaces[n]
        for attr, val in vars(sys.modules[n]).items():
            if attr in ("__name__", "__doc__"):  # (the copy's own)
                continue
            if id(val) in replace:
                space[attr] = replace[id(val)]
            elif isinstance(val, types.ModuleType) and val.__name__ in copies:
                space[attr] = copies[val.__name__]
            elif isinstance(val, types.FunctionType) or _is_dispatcher(val):
                space[attr] = rebind(val)
            else:
                space[attr] = val
    _TWINS[key] = copies
    return copies
