"""Fixtures for the data pipeline tests: small datasets written with lerobot's own writer in
each preset's schema, and one converted UniACT mix of them (all generated, nothing downloaded)."""

import json

import pytest

from abot.data.convert import convert
from abot.data.fixtures import write_aloha, write_libero
from abot.data.source import Source


@pytest.fixture(scope="session")
def libero_root(tmp_path_factory):
    # Small data files: the episodes spread over several, as in real datasets.
    root = tmp_path_factory.mktemp("src") / "libero"
    root = write_libero(root, episodes=6, length=lambda e: 24 + 3 * e, file_mb=0.02)
    assert len(list((root / "data").rglob("*.parquet"))) >= 3
    return root


@pytest.fixture(scope="session")
def aloha_root(tmp_path_factory):
    return write_aloha(tmp_path_factory.mktemp("src") / "aloha", episodes=3, length=30)


@pytest.fixture(scope="session")
def mix(tmp_path_factory, libero_root, aloha_root):
    """A converted UniACT dataset of the two fixtures, with subtask annotations on LIBERO."""
    sub = libero_root / "meta" / "subtasks.jsonl"
    sub.write_text(
        "\n".join(
            json.dumps(d)
            for d in [
                {"episode_index": 0, "start": 0, "end": 10, "instruction": "reach for the bowl"},
                {
                    "episode_index": 0,
                    "start": 10,
                    "end": 24,
                    "instruction": "Place it on the plate.",
                },
                {"episode_index": 1, "start": 5, "end": 9, "instruction": "\\x1b[0m"},
            ]
        )
    )
    libero = Source.from_preset("libero", libero_root)
    libero = Source(**{**libero.__dict__, "subtasks": "meta/subtasks.jsonl"})
    out = tmp_path_factory.mktemp("uniact") / "mix"
    report = convert(
        [libero, Source.from_preset("aloha", aloha_root)], out, workers=2, progress=False
    )
    return out, report
