"""`python/srcloc/_core.pyi`, the hand-written stub of the Rust extension, against the
compiled module: the same public names, and for every function, class constructor and
method the same parameters in the same order (issue #30)."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

from srcloc import _core

STUB = Path(_core.__file__).resolve().parent / "_core.pyi"


def _stub() -> ast.Module:
    return ast.parse(STUB.read_text())


def _parameters(node: ast.FunctionDef) -> list[str]:
    args = node.args
    names = [a.arg for a in [*args.posonlyargs, *args.args, *args.kwonlyargs]]
    return [n for n in names if n != "self"]


def _compiled_parameters(obj) -> list[str]:
    return [p for p in inspect.signature(obj).parameters if p != "self"]


def test_the_stub_names_what_the_module_holds():
    stub = set()
    for node in _stub().body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            stub.add(node.name)
        elif isinstance(node, ast.AnnAssign):
            stub.add(node.target.id)
    compiled = {n for n in dir(_core) if not n.startswith("_")}
    assert stub - {"__version__"} == compiled


def test_every_signature_in_the_stub_is_the_compiled_one():
    checked = 0
    for node in _stub().body:
        if isinstance(node, ast.FunctionDef):
            assert _parameters(node) == _compiled_parameters(getattr(_core, node.name)), node.name
            checked += 1
        elif isinstance(node, ast.ClassDef):
            cls = getattr(_core, node.name)
            members = {n for n in dir(cls) if not n.startswith("_")}
            stub_members = set()
            for item in node.body:
                if not isinstance(item, ast.FunctionDef):
                    continue
                if item.name == "__init__":
                    assert _parameters(item) == _compiled_parameters(cls), node.name
                    checked += 1
                    continue
                stub_members.add(item.name)
                if not any(getattr(d, "id", None) == "property" for d in item.decorator_list):
                    compiled = _compiled_parameters(getattr(cls, item.name))
                    assert _parameters(item) == compiled, f"{node.name}.{item.name}"
                    checked += 1
            assert stub_members == members, node.name
    assert checked >= 20
