"""The privileged-state variant: the source's own state vector carried through conversion, the
loader, the policy and inference (`abot demo --state`)."""

import json
import shutil

import numpy as np
import pytest
import torch

from abot.data.loader import RawDataset, UniActDataset
from abot.policy.model import AMLPolicy, PolicyConfig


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
        rtol=0, atol=1e-6,  # stored as float32
    )  # fmt: skip
    # Off by default: not read, not returned.
    plain = UniActDataset(mw_uniact, cameras=())
    assert plain.native_dim == 0 and "observation.native_state" not in plain.get_batch([0])


def test_older_dataset_without_the_column_is_a_clear_error(mw_uniact, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(mw_uniact, old)
    info = json.loads((old / "meta/info.json").read_text())
    del info["features"]["observation.native_state"]
    (old / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="native_state: .* no observation.native_state column"):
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
    cfg = PolicyConfig(size="tiny", horizon=4, native_state=3, vocabulary=("reach",))
    features = AMLPolicy(cfg).features
    x = np.array([[0.10, 5.0, 0.0], [0.12, 7.0, 0.0], [0.14, 9.0, 0.0]])
    features.set_native_stats(x)
    np.testing.assert_allclose(features.native_mean.numpy(), [0.12, 7.0, 0.0], rtol=1e-6)
    std = x.std(axis=0)
    np.testing.assert_allclose(features.native_scale.numpy(), [1 / std[0], 1 / std[1], 0.0],
                               rtol=1e-5)  # fmt: skip
    # They are part of the weights, so a checkpoint carries them.
    assert {"native_mean", "native_scale"} <= {k.split(".")[-1] for k in features.state_dict()}


def test_non_finite_native_state_is_a_clear_error(mw_uniact, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    bad = tmp_path / "bad"
    shutil.copytree(mw_uniact, bad)
    path = next((bad / "data").rglob("*.parquet"))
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


def _probe_batch(b=4, native=5):
    g = torch.Generator().manual_seed(0)
    return {
        "instruction": ["reach the goal"] * b,
        "observation.state": torch.randn(b, 14, generator=g),
        "observation.images.main": torch.randint(
            0, 255, (b, 3, 32, 32), generator=g, dtype=torch.uint8
        ),  # fmt: skip
        "action": torch.randn(b, 4, 14, generator=g),
        "action_mask": torch.ones(b, 4, 14, dtype=torch.bool),
        "observation.native_state": torch.randn(b, native, generator=g),
    }


def _probe_policy(**kw):
    cfg = PolicyConfig(size="tiny", horizon=4, cameras=("main",), vocabulary=("reach",),
                       state_probe=5, **kw)  # fmt: skip
    torch.manual_seed(0)
    return AMLPolicy(cfg)


def test_state_probe_loss_is_the_weighted_error_on_varying_dims():
    policy = _probe_policy(probe_weight=0.5)
    x = np.random.default_rng(0).normal(size=(50, 5))
    x[:, 2] = 3.0  # constant in the training frames: not a target
    policy.probe.set_stats(x)
    batch = _probe_batch()
    losses = policy.train()(batch, torch.Generator().manual_seed(1))
    cond, mask = policy.features(batch)
    pred = policy.probe(cond, mask)
    target = batch["observation.native_state"] - torch.tensor(x.mean(0), dtype=torch.float32)
    target = target / torch.tensor(x.std(0), dtype=torch.float32)
    keep = [0, 1, 3, 4]
    want = 0.5 * ((pred - target)[:, keep] ** 2).mean()
    torch.testing.assert_close(losses["probe"], want, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(losses["loss"], losses["flow"] + losses["probe"])
    batch["observation.native_state"][:, 2] += 100.0
    torch.testing.assert_close(policy(batch, torch.Generator().manual_seed(1))["probe"],
                               losses["probe"])  # fmt: skip
    # Its gradient reaches the image encoder: the point of the probe.
    policy.zero_grad()
    policy.probe.loss(cond, mask, batch["observation.native_state"]).backward()
    assert policy.features.images[0].net[0].weight.grad.abs().sum() > 0


def test_state_probe_is_a_training_target_never_an_input():
    policy = _probe_policy().eval()
    with torch.no_grad():  # zero-initialised outputs would ignore every input
        for p in policy.parameters():
            p.normal_(0.0, 0.2)
    batch = _probe_batch()
    a = policy.sample(batch, generator=torch.Generator().manual_seed(3))
    other = dict(batch, **{"observation.native_state": batch["observation.native_state"] + 5})
    assert torch.equal(a, policy.sample(other, generator=torch.Generator().manual_seed(3)))
    del other["observation.native_state"]
    assert torch.equal(a, policy.sample(other, generator=torch.Generator().manual_seed(3)))
    with pytest.raises(ValueError, match="state_probe: the batch has no observation.native_state"):
        policy.train()(other)
    with pytest.raises(ValueError, match="probe_weight > 0"):
        PolicyConfig(state_probe=5, probe_weight=0.0)


def test_training_with_the_state_probe(mw_uniact, tmp_path):
    from abot.policy.inference import TrainedPolicy
    from abot.policy.train import Data, TrainConfig, train

    cfg = TrainConfig(data=str(mw_uniact), out=str(tmp_path / "probe"), size="tiny",
                      batch_size=8, max_steps=3, warmup=1, k_draws=2, log_every=1, val_every=3,
                      val_frames=16, ckpt_every=3, progress=False, state_probe=0.5)  # fmt: skip
    ckpt = train(cfg)
    rows = [json.loads(x) for x in (tmp_path / "probe" / "metrics.jsonl").read_text().splitlines()]
    assert all(r["probe"] > 0 for r in rows if "loss" in r)
    policy = TrainedPolicy(ckpt, steps=2)
    assert policy.cfg.state_probe == 39 and policy.cfg.native_state == 0
    assert policy.cfg.probe_weight == 0.5
    data = Data(cfg, 0, 1)  # the targets are standardised with the training frames only
    want = data.ds.native[data.train_frames].mean(0)
    np.testing.assert_allclose(policy.model.probe.mean.numpy(), want, rtol=1e-5, atol=1e-6)
    # It acts from the image and the hand's state alone, as without the probe.
    state = np.zeros(39)
    state[:4] = [0.0, 0.6, 0.2, 1.0]
    obs = {"state": state, "instruction": "reach the goal",
           "images": {"corner": np.zeros((32, 32, 3), np.uint8)}}  # fmt: skip
    policy.reset("reach-v3", "reach the goal", 0)
    assert policy.act(obs).shape == (1, 4)
