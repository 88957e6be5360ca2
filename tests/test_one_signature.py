"""Compiled code calls cdqp's cached numba dispatchers with the types Python callers use.

numba types a call from compiled code with a literal ``False``, ``True``, ``0`` or ``-1``
as ``Literal[bool](False)`` (etc.) and an argument left to its default as ``omitted``: the
callee is then compiled a second time for those types, beside the ``bool``/``int64``/
``float64`` of every other caller (a 2-5 s compile each, on every first run). So a call
from a compiled function to a cdqp dispatcher passes every argument, and no bare bool or
integer literal (``np.bool_(False)``, ``np.int64(0)`` instead). Checked statically, on
the source: a cold compile to look at the signatures would take a minute. (Not seen
here: a literal reaching the call through a variable, ``n = 0; f(n)``, and callers
compiled through an alias; ``np.int64``/``np.bool_`` at the binding fixes those too.)
"""

from __future__ import annotations

import ast
from pathlib import Path

import cdqp

SRC = Path(cdqp.__file__).parent


def _decorator_names(fn: ast.FunctionDef) -> list[str]:
    out = []
    for d in fn.decorator_list:
        node = d.func if isinstance(d, ast.Call) else d
        out.append(ast.unparse(node))
    return out


def _is_dispatcher(fn: ast.FunctionDef) -> bool:
    return any(n in ("numba.njit", "njit", "numba.jit") for n in _decorator_names(fn))


def _is_compiled(fn: ast.FunctionDef) -> bool:
    return any(n in ("numba.njit", "njit", "numba.jit", "register_jitable",
                     "numba.extending.register_jitable") for n in _decorator_names(fn))


def _modules() -> dict[str, ast.Module]:
    return {str(p.relative_to(SRC)): ast.parse(p.read_text(encoding="utf-8"))
            for p in sorted(SRC.rglob("*.py"))}


def _dispatchers(trees: dict[str, ast.Module]) -> dict[str, dict[str, ast.FunctionDef]]:
    """Every ``@numba.njit`` function, and every ``name = numba.njit(...)(f)`` alias:
    name -> {module path: definition}."""
    defs: dict[str, dict[str, ast.FunctionDef]] = {}
    for path, tree in trees.items():
        plain = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and _is_dispatcher(node):
                defs.setdefault(node.name, {})[path] = node
            if (isinstance(node, ast.Assign) and isinstance(node.value, ast.Call)
                    and isinstance(node.value.func, ast.Call)
                    and ast.unparse(node.value.func.func) in ("numba.njit", "njit")
                    and node.value.args and isinstance(node.value.args[0], ast.Name)
                    and node.value.args[0].id in plain):
                for t in node.targets:
                    if isinstance(t, ast.Name):
                        defs.setdefault(t.id, {})[path] = plain[node.value.args[0].id]
    return defs


def _n_params(candidates: dict[str, ast.FunctionDef], path: str) -> int:
    """The callee's positional parameters: its definition in the caller's module if
    there is one, else the fewest of the definitions of that name (never a false
    report)."""
    if path in candidates:
        fns = [candidates[path]]
    else:
        fns = list(candidates.values())
    return min(len(f.args.posonlyargs) + len(f.args.args) for f in fns)


def _int_or_bool_literal(node: ast.expr) -> object | None:
    """The value of a bare bool or integer literal (``-1`` included), else None."""
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        node = node.operand
    if isinstance(node, ast.Constant) and isinstance(node.value, (bool, int)):
        return node.value
    return None


def _callee(call: ast.Call) -> str | None:
    if isinstance(call.func, ast.Name):
        return call.func.id
    if isinstance(call.func, ast.Attribute):
        return call.func.attr
    return None


def _findings() -> list[str]:
    trees = _modules()
    disp = _dispatchers(trees)
    found = []
    for path, tree in trees.items():
        for fn in ast.walk(tree):
            if not (isinstance(fn, ast.FunctionDef) and _is_compiled(fn)):
                continue
            for call in ast.walk(fn):
                if not isinstance(call, ast.Call):
                    continue
                name = _callee(call)
                if name not in disp:
                    continue
                where = f"{path}:{call.lineno} {fn.name} -> {name}"
                for a in [*call.args, *(k.value for k in call.keywords)]:
                    value = _int_or_bool_literal(a)
                    if value is not None:
                        found.append(f"{where}: literal {ast.unparse(a)}")
                if any(isinstance(a, ast.Starred) for a in call.args):
                    continue  # (a tuple unpacked: its length is not known here)
                n_params = _n_params(disp[name], path)
                if len(call.args) + len(call.keywords) < n_params:
                    found.append(f"{where}: {n_params - len(call.args) - len(call.keywords)}"
                                 " argument(s) left to their defaults")
    return found


def test_compiled_callers_pass_no_literal_and_no_default():
    assert _findings() == []


def test_the_check_sees_a_literal_and_an_omitted_default(tmp_path, monkeypatch):
    """The check itself: a compiled caller passing ``False``, ``-1`` or a keyword ``2``,
    or leaving an argument to its default, is reported for each; floats are not."""
    bad = ("import numba\n\n@numba.njit(cache=True)\ndef callee(x, flag, y=0.0):\n"
           "    return x\n\n@numba.njit(cache=True)\ndef caller(x):\n"
           "    return callee(x, False) + callee(x, -1, y=2) + callee(x, 0.5, y=0.0)\n")
    pkg = tmp_path / "cdqp"
    pkg.mkdir()
    (pkg / "m.py").write_text(bad, encoding="utf-8")
    monkeypatch.setattr(__import__(__name__, fromlist=["SRC"]), "SRC", pkg)
    found = _findings()
    assert [f.split(": ", 1)[1] for f in found] == [
        "literal False", "1 argument(s) left to their defaults", "literal -1",
        "literal 2"], found  # (a keyword literal too; 0.5 and 0.0 are floats: fine)
