"""The privileged-state variant: the source's own state vector carried through conversion, the
loader, the policy and inference (`abot demo --state`)."""

import json
import shutil

import numpy as np
import pytest
import torch

from abot.data.loader import RawDataset, UniActDataset
from abot.policy.config import PolicyConfig
from abot.policy.features import NATIVE_STD_FLOOR
from abot.policy.model import AMLPolicy


def test_native_state_is_the_recorded_observation(mw_uniact):
    ds = UniActDataset(mw_uniact, cameras=(), native_state=True)
    assert ds.native_dim == 39  # MetaWorld's observation: hand, gripper, objects, goal
    raw = RawDataset(mw_uniact.parent / "raw", keys=("observation.state",))
    # Every source episode was kept, in order, so frames line up one to one.
    assert len(raw) == len(ds)
    idx = [0, 7, len(ds) - 1]
    np.testing.assert_allclose(
        ds.get_batch(idx)["observation.native_state"],
        raw.get_batch(idx)["observation.state"],
        rtol=0,
        atol=1e-6,  # stored as float32
    )
    # Off by default: not read, not returned.
    plain = UniActDataset(mw_uniact, cameras=())
    assert plain.native_dim == 0 and "observation.native_state" not in plain.get_batch([0])


def test_a_dataset_of_an_older_format_is_a_clear_error(mw_uniact, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(mw_uniact, old)
    meta = json.loads((old / "meta/abot_sources.json").read_text())
    meta["format"] = "uniact-1"  # one LeRobot dataset for the whole mix, before members
    (old / "meta/abot_sources.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format 'uniact-1', .* convert the sources again"):
        UniActDataset(old, native_state=True)


def test_policy_has_a_native_state_token():
    cfg = PolicyConfig(size="tiny", horizon=4, native_state=5, vocabulary=("reach",))
    features = AMLPolicy(cfg).features
    batch = {
        "observation.state": torch.zeros(2, 14),
        "observation.native_state": torch.zeros(2, 5),
        "instruction": ["reach", "reach"],
    }
    tokens, mask = features(batch)
    plain, _ = AMLPolicy(PolicyConfig(size="tiny", horizon=4, vocabulary=("reach",))).features(
        batch
    )
    assert tokens.shape[1] == plain.shape[1] + 1 and mask[:, -1].all()
    batch["observation.native_state"] = torch.ones(2, 5)
    changed, _ = features(batch)
    assert torch.equal(changed[:, :-1], tokens[:, :-1])
    assert not torch.allclose(changed[:, -1], tokens[:, -1])
    del batch["observation.native_state"]
    with pytest.raises(KeyError):
        features(batch)


def test_native_state_is_standardised_with_training_statistics():
    cfg = PolicyConfig(size="tiny", horizon=4, native_state=4, vocabulary=("reach",))
    # A dim that barely moved in training (std 8e-5) is scaled by 1 / NATIVE_STD_FLOOR, not
    # 1 / 8e-5: a 1 cm change at inference stays a standardised 1, not 120.
    x = np.array([[0.10, 5.0, 0.0, 0.3], [0.12, 7.0, 0.0, 0.3001], [0.14, 9.0, 0.0, 0.3002]])
    features = AMLPolicy(cfg).features
    features.set_native_stats(x)
    np.testing.assert_allclose(features.native_mean.numpy(), [0.12, 7.0, 0.0, 0.3001], rtol=1e-6)
    std = x.std(axis=0)
    assert 1e-5 < std[3] < NATIVE_STD_FLOOR
    want = [1 / std[0], 1 / std[1], 0.0, 1 / NATIVE_STD_FLOOR]
    np.testing.assert_allclose(features.native_scale.numpy(), want, rtol=1e-5)
    # They are part of the weights, so a checkpoint carries them.
    assert {"native_mean", "native_scale"} <= {k.split(".")[-1] for k in features.state_dict()}


def test_non_finite_native_state_is_a_clear_error(mw_uniact, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    bad = tmp_path / "bad"
    shutil.copytree(mw_uniact, bad)
    path = next((bad / "datasets" / "raw" / "data").rglob("*.parquet"))
    table = pq.read_table(path)
    rows = table["observation.native_state"].to_pylist()
    rows[3][5] = float("nan")
    col = pa.array(rows, type=table.schema.field("observation.native_state").type)
    i = table.schema.get_field_index("observation.native_state")
    pq.write_table(table.set_column(i, "observation.native_state", col), path)
    with pytest.raises(ValueError, match=r"native_state: frame 3, dim 5 .* is nan"):
        UniActDataset(bad, cameras=(), native_state=True)
    UniActDataset(bad, cameras=())  # not read unless asked for


def test_native_state_needs_the_embedded_features():
    with pytest.raises(ValueError, match="native_state: only the embedded features"):
        PolicyConfig(size="tiny", native_state=3, features="vlm:/nowhere")
