"""The chunked loader: raw mode equals LeRobotDataset + delta_timestamps on a lerobot-written
fixture (every frame, episode boundaries included); UniACT items are the normalised unified
chunks with held-gripper padding and the right masks; workers give the same batches."""

import numpy as np
import pytest
import torch

from abot.data.lerobot_io import fixed_list
from abot.data.loader import RawDataset, UniActDataset, make_loader
from abot.data.sampling import FrameIndex, FrameSampler, frame_probabilities
from abot.data.stats import load_stats
from abot.data.uniact import mix_columns
from abot_core.codec import normalize

H = 16


@pytest.mark.parametrize("horizon", [1, H, 40])
def test_raw_mode_equals_lerobot_with_delta_timestamps(libero_root, horizon):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fps = 20
    ref = LeRobotDataset(
        "fixture/libero",
        root=libero_root,
        delta_timestamps={"action": [i / fps for i in range(horizon)]},
    )
    raw = RawDataset(libero_root, horizon=horizon, images=["observation.images.image"])
    assert len(raw) == len(ref)
    ends = 0
    for i in range(len(ref)):
        a, b = ref[i], raw[i]
        assert torch.equal(a["action"], b["action"]), i
        assert torch.equal(a["action_is_pad"], b["action_is_pad"]), i
        assert torch.equal(a["observation.state"], b["observation.state"]), i
        assert torch.equal(
            (a["observation.images.image"] * 255).round().to(torch.uint8),
            b["observation.images.image"],
        ), i
        ends += bool(b["action_is_pad"].any())
    # Each episode's last horizon-1 frames have chunks that cross its end.
    assert ends == sum(min(24 + 3 * e, horizon - 1) for e in range(6))
    batch = raw.get_batch([0, 5, len(raw) - 1])
    assert batch["action"].shape == (3, horizon, 7)
    assert torch.equal(torch.from_numpy(batch["action"][2]), raw[len(raw) - 1]["action"])


def expected_items(root, horizon, level="dataset"):
    """Unified chunks built independently from the stored columns and the stored stats."""
    cols = mix_columns(root, ["action", "observation.state", "action_mask", "episode_index"])
    a = fixed_list(cols, "action")
    s = fixed_list(cols, "observation.state")
    m = fixed_list(cols, "action_mask", bool)
    ds = cols["dataset_index"].to_numpy()
    ep = cols["episode_index"].to_numpy()
    stats = load_stats(root)
    names = ["libero", "aloha"]
    emb = {"libero": "franka_panda_osc", "aloha": "aloha_vx300s_joints"}
    out = []
    for i in range(len(a)):
        st = {
            "dataset": stats["datasets"].get(names[ds[i]]),
            "overall": stats["overall"],
            "embodiment": stats["embodiments"].get(emb[names[ds[i]]]),
        }[level]
        last = np.flatnonzero((ep == ep[i]) & (ds == ds[i])).max()
        steps = np.arange(i, i + horizon)
        chunk = np.zeros((horizon, 14))
        mask = np.zeros((horizon, 14), bool)
        for k, t in enumerate(steps):
            if t <= last:
                chunk[k], mask[k] = a[t], m[i]
            else:
                chunk[k, [6, 13]] = a[last, [6, 13]]  # zero motion, gripper held
        n_chunk = normalize(chunk, st["action"], mask=m[i])
        n_state = normalize(s[i], st["observation.state"], mask=m[i])
        out.append((n_chunk, mask, n_state))
    return out


@pytest.mark.parametrize("level", ["dataset", "embodiment", "overall"])
def test_uniact_items_are_normalised_unified_chunks_with_held_gripper_padding(mix, level):
    out, _ = mix
    ds = UniActDataset(out, horizon=H, level=level)
    want = expected_items(out, H, level)
    for i in range(len(ds)):
        item = ds[i]
        chunk, mask, state = want[i]
        assert np.abs(item["action"].numpy() - chunk).max() <= 1e-6, i
        assert torch.equal(item["action_mask"], torch.from_numpy(mask)), i
        assert np.abs(item["observation.state"].numpy() - state).max() <= 1e-6, i
    last = ds[len(ds) - 1]
    assert not last["action_mask"][1:].any() and last["action_mask"][0].all()  # ALOHA: both arms
    first = ds[0]  # LIBERO: single arm in the right half
    assert not first["action_mask"][:, :7].any() and (first["action"][:, :7] == 0).all()
    assert first["instruction"] == "put the bowl on the plate"
    assert first["subtask"] == "reach for the bowl"
    assert first["observation.images.main"].dtype == torch.uint8
    assert first["camera_mask"].tolist() == [True, True]
    assert last["camera_mask"].tolist() == [True, False]  # ALOHA has no wrist view here
    assert (last["observation.images.wrist"] == 0).all()
    assert (int(first["dataset_id"]), int(last["dataset_id"])) == (0, 1)
    assert int(first["embodiment_id"]) == 1 and int(last["embodiment_id"]) == 0


def test_batches_equal_items_and_workers_equal_the_main_process(mix):
    out, _ = mix
    ds = UniActDataset(out, horizon=H)
    idx = [3, 0, 150, len(ds) - 1, 3]
    batch = ds.get_batch(idx)
    for k, i in enumerate(idx):
        item = ds[i]
        for key, v in item.items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(torch.as_tensor(batch[key][k]), v), key
            else:
                assert batch[key][k] == v
    p = frame_probabilities(FrameIndex.from_dataset(ds), "task")

    def epochs(workers):
        sampler = FrameSampler(p, num_samples=96, seed=7)
        loader = make_loader(
            ds, batch_size=32, sampler=sampler, num_workers=workers, persistent_workers=True
        )
        got = []
        for epoch in range(2):
            sampler.set_epoch(epoch)
            got += [b["action"] for b in loader]
        return got

    a, b = epochs(0), epochs(2)
    plain = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))  # item path, default collate
    assert torch.equal(plain["action"], torch.from_numpy(ds.get_batch([0, 1, 2, 3])["action"]))
    assert len(a) == len(b) == 6 and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not torch.equal(a[0], a[3])  # epochs differ


def test_numbers_only_and_bad_arguments(mix):
    out, _ = mix
    ds = UniActDataset(out, cameras=())
    assert not any(k.startswith("observation.images.") for k in ds[0])
    with pytest.raises(IndexError, match=f"index {len(ds)} out of range"):
        ds.get_batch([0, len(ds)])
    with pytest.raises(ValueError, match=r"cameras \['side'\] not in the dataset"):
        UniActDataset(out, cameras=["side"])
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        UniActDataset(out, horizon=0)
    with pytest.raises(ValueError, match="level must be dataset, embodiment or overall"):
        UniActDataset(out, level="robot")


def test_grouped_worker_batches_split_back_exactly(mix):
    out, _ = mix
    ds = UniActDataset(out, horizon=4, cameras=())
    sampler = FrameSampler(np.ones(len(ds)), num_samples=100, seed=2)
    for drop_last in (False, True):
        main = make_loader(ds, batch_size=32, sampler=sampler, drop_last=drop_last)
        work = make_loader(ds, batch_size=32, sampler=sampler, num_workers=2, drop_last=drop_last)
        a, b = list(main), list(work)
        assert len(a) == len(b) == len(main) == (3 if drop_last else 4)
        assert [len(x["action"]) for x in b] == ([32] * 3 if drop_last else [32, 32, 32, 4])
        assert all(torch.equal(x["action"], y["action"]) for x, y in zip(a, b, strict=True))
        assert all(x["instruction"] == y["instruction"] for x, y in zip(a, b, strict=True))


def test_loader_state_resumes_the_same_stream_with_workers(mix):
    out, _ = mix
    ds = UniActDataset(out, horizon=4, cameras=())
    p = np.ones(len(ds))

    def run(workers, stop=None, state=None):
        sampler = FrameSampler(p, num_samples=320, seed=5)
        if state is not None:
            sampler.load_state_dict(state)
        sampler.set_epoch(state["epoch"] if state else 1)  # same epoch: keeps the position
        loader = make_loader(ds, batch_size=32, sampler=sampler, num_workers=workers)
        got = []
        for b in loader:
            got.append(b["action"])
            if stop is not None and len(got) == stop:
                return got, loader.state_dict()
        return got, None

    whole, _ = run(0)
    head, state = run(2, stop=3)
    assert state["position"] == 96  # what was consumed, not what the workers prefetched
    tail, _ = run(2, state=state)
    assert len(head) + len(tail) == len(whole) == 10
    assert all(torch.equal(a, b) for a, b in zip(head + tail, whole, strict=True))
