"""A mix of sources with different cameras, resolutions, storage (video and PNG) and frame
rates: converted without re-encoding, served at one size, sampled and normalised across all of
it, and trained on."""

import json

import numpy as np
import pytest

from abot.data.convert import convert
from abot.data.fixtures import write_aloha, write_libero
from abot.data.images import resize
from abot.data.lerobot_io import read_info
from abot.data.loader import UniActDataset, make_loader
from abot.data.sampling import FrameIndex, FrameSampler, frame_probabilities
from abot.data.source import Source
from abot.data.stats import load_stats


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    base = tmp_path_factory.mktemp("three")
    png = write_libero(base / "png", episodes=4, length=20, size=32, fps=20)
    vid = write_libero(base / "vid", episodes=3, length=15, size=48, fps=10, videos=True, seed=1)
    alo = write_aloha(base / "alo", episodes=2, length=25, size=24)
    sources = [
        Source.from_preset("libero", png),
        Source.from_preset("libero", vid),
        Source.from_preset("aloha", alo),
    ]
    out = base / "mix"
    convert(sources, out, workers=2, progress=False)
    return out, (png, vid, alo)


@pytest.mark.filterwarnings("ignore:The video decoding and encoding capabilities:UserWarning")
def test_each_source_keeps_its_rate_shape_and_storage(three):
    out, (png, vid, alo) = three
    meta = json.loads((out / "meta" / "abot_sources.json").read_text())
    assert [(d["name"], d["fps"]) for d in meta["datasets"]] == [
        ("png", 20.0),
        ("vid", 10.0),
        ("alo", 50.0),
    ]
    feats = {n: read_info(out / "datasets" / n)["features"] for n in ("png", "vid", "alo")}
    assert feats["png"]["observation.images.main"]["dtype"] == "image"
    assert feats["vid"]["observation.images.main"]["dtype"] == "video"
    assert feats["vid"]["observation.images.main"]["shape"] == [48, 48, 3]
    assert feats["alo"]["observation.images.main"]["shape"] == [24, 24, 3]
    assert "observation.images.wrist" not in feats["alo"]
    videos = sorted((out / "datasets" / "vid" / "videos").rglob("*.mp4"))
    assert [f.read_bytes() for f in videos] == [
        f.read_bytes() for f in sorted((vid / "videos").rglob("*.mp4"))
    ]


@pytest.mark.filterwarnings("ignore:The video decoding and encoding capabilities:UserWarning")
def test_the_loader_serves_every_camera_at_one_size(three):
    out, _ = three
    with pytest.raises(
        ValueError,
        match=r"camera 'main' is stored at different sizes .*"
        r"give image_size",
    ):
        UniActDataset(out)
    ds = UniActDataset(out, image_size=32)
    native = {
        d: UniActDataset(out, cameras=["main"], image_size=s)
        for d, s in ((0, 32), (1, 48), (2, 24))
    }
    assert len(ds) == 4 * 20 + 3 * 15 + 2 * 25
    idx = [0, 85, 90, 124, 125, len(ds) - 1]  # every dataset, episode ends included
    batch = ds.get_batch(idx)
    assert batch["observation.images.main"].shape == (6, 3, 32, 32)
    assert batch["dataset_id"].tolist() == [0, 1, 1, 1, 2, 2]
    assert batch["camera_mask"].tolist() == [[True, True]] * 4 + [[True, False]] * 2
    assert (batch["observation.images.wrist"][4:] == 0).all()  # ALOHA has no wrist view
    for k, i in enumerate(idx):
        d = int(batch["dataset_id"][k])
        stored = native[d].get_batch([i])["observation.images.main"][0].transpose(1, 2, 0)
        want = resize(stored[None], 32)[0].transpose(2, 0, 1)
        assert np.array_equal(batch["observation.images.main"][k], want), i
    # Workers, and the cameras' threads of a loader without workers, serve the same frames.
    for workers, threads in ((2, 1), (0, 2)):
        loader = make_loader(ds, batch_size=6, sampler=idx, num_workers=workers)
        assert ds.camera_threads == threads
        got = next(iter(loader))
        for cam in ("main", "wrist"):
            key = f"observation.images.{cam}"
            assert np.array_equal(got[key].numpy(), batch[key]), (workers, cam)


def test_sampling_and_statistics_span_the_whole_mix(three):
    out, _ = three
    ds = UniActDataset(out, cameras=(), image_size=32)
    index = FrameIndex.from_dataset(ds)
    assert index.dataset_names == ("png", "vid", "alo")
    p = frame_probabilities(index, "multilevel", single_arm_share=None)  # datasets equal
    for d in range(3):
        assert p[ds.dataset == d].sum() == pytest.approx(1 / 3)
    draws = np.array(list(FrameSampler(p, num_samples=3000, seed=0)))
    assert set(np.unique(ds.dataset[draws])) == {0, 1, 2}
    stats = load_stats(out)
    count = lambda g: max(g["action"].to_dict()["count"])  # noqa: E731
    assert [count(stats["datasets"][n]) for n in ("png", "vid", "alo")] == [80, 45, 50]
    assert count(stats["embodiments"]["franka_panda_osc"]) == 125
    assert count(stats["overall"]) == 175


@pytest.mark.filterwarnings("ignore:The video decoding and encoding capabilities:UserWarning")
def test_a_policy_trains_on_the_mix(three, tmp_path, capsys):
    from abot.cli import main

    out, _ = three
    sets = [
        "policy.size=tiny",
        "data.batch_size=8",
        "policy.k_draws=1",
        "log.val_frames=16",
        "log.progress=false",
        "optim.max_steps=3",
        "data.image_size=32",
        "data.workers=2",
    ]
    args = ["train", "--data", str(out), "--out", str(tmp_path / "run")]
    args += [x for kv in sets for x in ("--set", kv)]
    assert main(args) == 0
    assert "step_0000003" in capsys.readouterr().out
    rows = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(np.isfinite(r["loss"]) for r in rows if "loss" in r)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["data"]["image_size"] == 32
