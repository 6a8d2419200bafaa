"""The stubs (python/abot_core/*.pyi) are where each binding's docstring is written; the
built extension must show the same text at run time (scripts/sync_binding_docs.py copies it
into the bindings)."""

import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from sync_binding_docs import FILES, STUBS, stub_docs  # noqa: E402


@pytest.mark.parametrize("stub", sorted(FILES.values()))
def test_runtime_docs_are_the_stubs(stub):
    module = importlib.import_module(
        "abot_core" if stub == "__init__.pyi" else f"abot_core.{stub[:-4]}"
    )
    docs = stub_docs(STUBS / stub)
    assert docs, stub
    differ = []
    for name, doc in docs.items():
        obj = module
        for part in name.split("."):
            obj = getattr(obj, part, None)
        if obj is None or not callable(obj) and not isinstance(obj, property | type):
            obj = getattr(type(module), name, None) if obj is None else obj
        if obj is None:
            continue  # a Python-level name of the stub (a type alias, a constant)
        runtime = inspect.cleandoc(obj.__doc__ or "")
        if runtime != doc:
            differ.append(name)
    assert not differ, f"{stub}: docs differ for {differ}; run scripts/sync_binding_docs.py"


def test_the_bindings_are_in_sync_with_the_stubs():
    run = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "sync_binding_docs.py"), "--check"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stdout
