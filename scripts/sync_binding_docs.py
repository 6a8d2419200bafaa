"""Writes each documented name's docstring from the stubs (python/abot_core/*.pyi, the one
place they are written) into the PyO3 bindings' doc comments (crates/abot-py/src/*.rs), so
that ``help()`` at run time shows what an editor shows from the stubs.

    .venv/bin/python scripts/sync_binding_docs.py          # rewrite the bindings
    .venv/bin/python scripts/sync_binding_docs.py --check  # exit 1 if one is out of date

A test compares the built extension's ``__doc__`` with the stubs, so an edit to one side
alone fails ``make test``.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STUBS = ROOT / "python" / "abot_core"
BINDINGS = ROOT / "crates" / "abot-py" / "src"
# Binding file -> the stub of the module it fills.
FILES = {
    "lib.rs": "__init__.pyi",
    "error.rs": "__init__.pyi",
    "rotation.rs": "rotation.pyi",
    "kinematics.rs": "kinematics.pyi",
    "codec.rs": "codec.pyi",
    "fast.rs": "fast.pyi",
}
_ITEM = re.compile(r"^(\s*)(?:pub(?:\(crate\))? )?(?:fn|struct|enum) (\w+)")
_NAME = re.compile(r'name\s*=\s*"(\w+)"')
_EXCEPTION = re.compile(r'(create_exception!\(\s*\w+,\s*(\w+),\s*\w+,\s*)"((?:[^"\\]|\\.)*)"')


def stub_docs(stub: Path) -> dict[str, str]:
    """Qualified name (``f``, ``Class``, ``Class.method``) -> docstring, from one stub."""
    docs: dict[str, str] = {}

    def walk(body: list[ast.stmt], prefix: str) -> None:
        for node in body:
            if isinstance(node, ast.FunctionDef | ast.ClassDef):
                doc = ast.get_docstring(node)
                name = prefix + node.name
                if doc is not None and name not in docs:  # the first of overloads that has one
                    docs[name] = inspect.cleandoc(doc)
                if isinstance(node, ast.ClassDef):
                    walk(node.body, name + ".")

    walk(ast.parse(stub.read_text()).body, "")
    return docs


def python_items(lines: list[str]) -> list[tuple[int, int, str]]:
    """(first line of the item's doc-and-attribute block, line of the item, Python name) of
    every pyfunction, pyclass and pymethods method in a binding file."""
    items = []
    owner: str | None = None  # the class whose #[pymethods] block we are in
    depth_at_owner = 0
    depth = 0
    pending_methods = False
    for i, line in enumerate(lines):
        stripped = line.strip()
        if stripped.startswith("#[pymethods]"):
            pending_methods = True
        m = _ITEM.match(line)
        if pending_methods and stripped.startswith("impl "):
            owner = stripped.split()[1].rstrip("{").strip()
            depth_at_owner, pending_methods = depth, False
        elif m:
            start = i
            while start > 0 and lines[start - 1].strip().startswith(("#[", "///", "#[pyo3")):
                start -= 1
            attrs = [x.strip() for x in lines[start:i] if x.strip().startswith("#[")]
            named = next((n.group(1) for a in attrs if (n := _NAME.search(a))), None)
            getter = next((a for a in attrs if a.startswith("#[getter")), None)
            if getter and "(" in getter:
                named = getter.split("(")[1].rstrip(")]").strip()
            name = named or m.group(2)
            if any(a.startswith("#[pyfunction") for a in attrs):
                items.append((start, i, name))
            elif any(a.startswith("#[pyclass") for a in attrs):
                items.append((start, i, name))
            elif owner is not None and depth > depth_at_owner:
                items.append((start, i, f"{owner}.{name}"))
        depth += line.count("{") - line.count("}")
        if owner is not None and depth <= depth_at_owner:
            owner = None
    return items


def rewrite(text: str, docs: dict[str, str], class_names: dict[str, str]) -> str:
    def exception(m: re.Match[str]) -> str:
        doc = docs.get(m.group(2))
        if doc is None:
            return m.group(0)
        return m.group(1) + '"' + doc.replace("\\", "\\\\").replace('"', '\\"') + '"'

    text = _EXCEPTION.sub(exception, text)
    lines = text.split("\n")
    for start, at, name in reversed(python_items(lines)):
        name = ".".join(class_names.get(p, p) for p in name.split("."))
        if name not in docs:
            continue
        indent = re.match(r"\s*", lines[at]).group(0)  # type: ignore[union-attr]
        block = lines[start:at]
        attrs = [x for x in block if not x.strip().startswith("///")]
        doc = [f"{indent}///" + (f" {x}" if x else "") for x in docs[name].split("\n")]
        lines[start:at] = doc + attrs
    return "\n".join(lines)


def class_map(text: str) -> dict[str, str]:
    """Rust struct name -> Python class name (``#[pyclass(name = "...")]``)."""
    out = {}
    lines = text.split("\n")
    for i, line in enumerate(lines):
        if line.strip().startswith("#[pyclass"):
            j = i
            while not _ITEM.match(lines[j]):
                j += 1
            rust = _ITEM.match(lines[j]).group(2)  # type: ignore[union-attr]
            named = _NAME.search(" ".join(lines[i:j]))
            out[rust] = named.group(1) if named else rust
    return out


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    stale = []
    for rs, pyi in FILES.items():
        path = BINDINGS / rs
        text = path.read_text()
        new = rewrite(text, stub_docs(STUBS / pyi), class_map(text))
        if new != text:
            stale.append(rs)
            if not args.check:
                path.write_text(new)
    if args.check and stale:
        print(f"out of date with the stubs: {stale}; run scripts/sync_binding_docs.py")
        return 1
    print("rewrote " + (", ".join(stale) or "nothing") if not args.check else "in sync")
    return 0


if __name__ == "__main__":
    sys.exit(main())
