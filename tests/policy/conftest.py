"""A small image dataset for the policy tests: two MetaWorld tasks recorded by the experts at
32×32 and converted to UniACT."""

import pytest


@pytest.fixture(scope="session")
def mw_uniact(tmp_path_factory):
    from abot.data.convert import convert
    from abot.data.source import parse_source
    from abot.sim.record import record

    root = tmp_path_factory.mktemp("policy_data")
    record(
        "metaworld",
        ["reach-v3", "button-press-topdown-v3"],
        3,
        root / "raw",
        cameras=["corner"],
        size=32,
        seed=5,
        workers=2,
        progress=False,
    )
    convert([parse_source(f"metaworld:{root / 'raw'}")], root / "uniact", workers=1, progress=False)
    return root / "uniact"
