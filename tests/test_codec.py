"""abot_core.codec: statistics against numpy on pooled data, normalisation, dual-arm padding.

Tolerances: count/mean/std/min/max ≤ 1e-9 relative to numpy (they pool exactly); quantiles within
1e-4 of each dimension's range (the bar for a bounded-memory sketch; the sketch
guarantees 3.1e-5); normalise round trips ≤ 1e-6 (observed ≈ 1e-15).
"""

import json

import numpy as np
import pytest

import abot_core
from abot_core.codec import NormStats, normalize, pad_to_dual, unnormalize, unpad_from_dual

rng = np.random.default_rng(11)


def assert_matches_numpy(stats: NormStats, pooled: np.ndarray, levels=(0.01, 0.99)):
    d = stats.to_dict()
    rng_ = pooled.max(0) - pooled.min(0)
    assert d["count"] == [len(pooled)] * pooled.shape[1]
    np.testing.assert_allclose(
        d["mean"], pooled.mean(0), rtol=1e-9, atol=1e-12 * np.abs(pooled).max()
    )
    np.testing.assert_allclose(
        d["std"], pooled.std(0), rtol=1e-9, atol=1e-12 * np.abs(pooled).max()
    )
    assert d["min"] == pooled.min(0).tolist() and d["max"] == pooled.max(0).tolist()
    for level in levels:
        key = f"q{round(level * 100):02d}"
        err = np.abs(np.array(d[key]) - np.quantile(pooled, level, axis=0))
        assert (err <= 1e-4 * np.maximum(rng_, 1e-300)).all(), (key, err / rng_)


def test_offset_episodes_pool_exactly():
    """lerobot averages per-episode quantiles: on episodes offset by 1,000 its q01 is 1000.0
    where the pooled q01 is ≈ 1.5. Merging our per-episode statistics gives the pooled one."""
    episodes = [rng.normal(size=(500, 3)) + 1000.0 * k for k in range(10)]
    per_episode = [NormStats(3).update(e) for e in episodes]
    merged = per_episode[0]
    for s in per_episode[1:]:
        merged = merged.merge(s)
    pooled = np.concatenate(episodes)
    assert_matches_numpy(merged, pooled)
    assert abs(merged.to_dict()["q01"][0] - np.quantile(pooled[:, 0], 0.01)) < 0.1


@pytest.mark.parametrize("levels", [(0.01, 0.99), (0.01, 0.1, 0.5, 0.9, 0.99)])
def test_streaming_batches_match_numpy(levels):
    data = np.concatenate(
        [
            rng.normal(size=(20_000, 4)) * [1, 1e-3, 50, 1] + [0, 5, -3, 1e6],
            rng.exponential(size=(20_000, 4)) * 1e3,
        ]
    )
    rng.shuffle(data)
    stats = NormStats(4, quantiles=levels)
    for batch in np.array_split(data, 37):
        stats.update(batch)
    assert_matches_numpy(stats, data, levels)
    assert set(stats.to_dict()) == {"mean", "std", "min", "max", "count"} | {
        f"q{round(q * 100):02d}" for q in levels
    }


def test_merge_across_workers_in_any_order_and_range_growth():
    parts = [rng.uniform(-1, 1, size=(3_000, 2)) * 10.0**k for k in range(-3, 4)]
    stats = [NormStats(2).update(p) for p in parts]
    forward = stats[0]
    for s in stats[1:]:
        forward = forward.merge(s)
    backward = stats[-1]
    for s in reversed(stats[:-1]):
        backward = backward.merge(s)
    pooled = np.concatenate(parts)
    assert_matches_numpy(forward, pooled)
    assert_matches_numpy(backward, pooled)


def test_masks_leave_values_out():
    x = rng.normal(size=(1_000, 3))
    per_dim = NormStats(3).update(x, mask=np.array([True, False, True]))
    assert per_dim.to_dict()["count"] == [1000, 0, 1000]
    per_value = rng.random((1_000, 3)) < 0.7
    s = NormStats(3).update(x, mask=per_value)
    for j in range(3):
        col = x[per_value[:, j], j]
        assert s.to_dict()["count"][j] == len(col)
        assert abs(s.to_dict()["mean"][j] - col.mean()) < 1e-12


def test_constant_and_tiny_ranges():
    x = np.column_stack(
        [np.full(100, 3.25), 1e-300 * rng.normal(size=100), 1e150 * rng.random(100)]
    )
    s = NormStats(3).update(x)
    d = s.to_dict()
    assert d["q01"][0] == 3.25 and d["q99"][0] == 3.25 and d["std"][0] == 0.0
    assert_matches_numpy(s, x)


def test_save_load_and_dict_round_trips(tmp_path):
    x = rng.normal(size=(2_000, 5))
    s = NormStats(5).update(x)
    lerobot_style = tmp_path / "stats.json"
    s.save(lerobot_style)
    plain = json.loads(lerobot_style.read_text())
    assert set(plain) == {"mean", "std", "min", "max", "count", "q01", "q99"}
    assert all(isinstance(v, float) for v in plain["q01"])
    loaded = NormStats.load(lerobot_style)
    assert loaded.to_dict() == s.to_dict()
    y = rng.normal(size=(10, 5))
    assert np.array_equal(normalize(y, loaded, mode="quantile"), normalize(y, s, mode="quantile"))
    with pytest.raises(ValueError, match="loaded without their quantile sketch"):
        loaded.merge(s)
    resumable = tmp_path / "resumable.json"
    s.save(resumable, sketch=True)
    again = NormStats.load(resumable)
    more = rng.normal(size=(500, 5)) + 3
    assert again.update(more).to_dict() == s.merge(NormStats(5).update(more)).to_dict()
    assert NormStats.from_dict(s.to_dict(sketch=True)).to_dict() == s.to_dict()


def test_every_saved_quantile_comes_back(tmp_path):
    x = rng.normal(size=(1_000, 3))
    s = NormStats(3, quantiles=(0.01, 0.5, 0.99, 0.999)).update(x)
    for sketch in (False, True):
        path = tmp_path / f"s{sketch}.json"
        s.save(path, sketch=sketch)
        back = NormStats.load(path)
        assert back.quantiles == [0.01, 0.5, 0.99, 0.999]
        assert back.to_dict() == s.to_dict()
        assert NormStats.from_dict(s.to_dict(sketch=sketch)).to_dict() == s.to_dict()
    # Asking for fewer levels reads just those; asking for one not saved is an error.
    assert set(NormStats.from_dict(s.to_dict(), (0.5,)).to_dict()) >= {"q50"}
    with pytest.raises(ValueError, match=r"missing list \"q90\""):
        NormStats.from_dict(s.to_dict(), (0.9,))


@pytest.mark.parametrize("mode", ["min_max", "quantile", "mean_std"])
def test_normalize_round_trip_zero_range_and_masks(mode):
    x = rng.normal(size=(5_000, 4)) * [1, 2, 0, 5] + [0, 1, 7, -2]  # dim 2 is constant
    stats = NormStats(4).update(x)
    y = normalize(x, stats, mode=mode)
    assert np.isfinite(y).all() and (y[:, 2] == 0).all()
    assert np.abs(unnormalize(y, stats, mode=mode) - x).max() <= 1e-6
    mask = np.array([True, False, True, True])
    ym = normalize(x, stats, mode=mode, mask=mask)
    assert (ym[:, 1] == 0).all() and (unnormalize(ym, stats, mode=mode, mask=mask)[:, 1] == 0).all()
    if mode == "min_max":
        assert np.abs(y[:, [0, 1, 3]]).max() <= 1 + 1e-12
        assert np.isclose(y[:, 0].min(), -1) and np.isclose(y[:, 0].max(), 1)


def test_quantile_clip_and_against_lerobot_formula():
    x = rng.normal(size=(10_000, 2))
    stats = NormStats(2).update(x)
    d = stats.to_dict()
    lo, hi = np.array(d["q01"]), np.array(d["q99"])
    expected = 2 * (x - lo) / (hi - lo) - 1  # lerobot's QUANTILES mode
    assert np.abs(normalize(x, stats, mode="quantile") - expected).max() <= 1e-12
    clipped = normalize(x, stats, mode="quantile", clip=True)
    assert clipped.min() == -1 and clipped.max() == 1
    mean, std = np.array(d["mean"]), np.array(d["std"])
    assert np.abs(normalize(x, stats, mode="mean_std") - (x - mean) / std).max() <= 1e-12


def test_pad_to_dual_and_back():
    x = rng.normal(size=(3, 5, 7))
    right, mask = pad_to_dual(x)
    assert right.shape == (3, 5, 14) and mask.dtype == bool
    assert mask.tolist() == [False] * 7 + [True] * 7
    assert (right[..., :7] == 0).all() and np.array_equal(right[..., 7:], x)
    left, lmask = pad_to_dual(x, arm="left")
    assert lmask.tolist() == [True] * 7 + [False] * 7 and np.array_equal(left[..., :7], x)
    assert np.array_equal(unpad_from_dual(right), x)
    assert np.array_equal(unpad_from_dual(left, arm="left"), x)


def test_bad_input():
    with pytest.raises(ValueError, match="dim: must be at least 1"):
        NormStats(0)
    with pytest.raises(ValueError, match=r"quantiles\[1\] = 1.5 is not in \[0, 1\]"):
        NormStats(2, quantiles=(0.1, 1.5))
    s = NormStats(3)
    with pytest.raises(ValueError, match=r"x: expected shape \(N, 3\), got \(4, 2\)"):
        s.update(np.zeros((4, 2)))
    bad = np.zeros((4, 3))
    bad[2, 1] = np.nan
    with pytest.raises(abot_core.AbotError, match=r"x\[2, 1\] is NaN"):
        s.update(bad)
    with pytest.raises(ValueError, match=r"mask: expected shape \(3,\) or \(4, 3\), got \(2,\)"):
        s.update(np.zeros((4, 3)), mask=np.array([True, False]))
    with pytest.raises(TypeError, match="mask: expected a numpy bool array"):
        s.update(np.zeros((4, 3)), mask=np.array([1, 0, 1]))
    with pytest.raises(ValueError, match="other: dim 2 with quantiles .* cannot merge with dim 3"):
        s.merge(NormStats(2))
    with pytest.raises(ValueError, match='mode: unknown value "minmax"'):
        normalize(np.zeros((2, 3)), s, mode="minmax")
    with pytest.raises(ValueError, match="quantile mode needs the q01 quantile"):
        normalize(
            np.zeros((2, 3)),
            NormStats(3, quantiles=(0.5,)).update(np.ones((2, 3))),
            mode="quantile",
        )
    with pytest.raises(ValueError, match=r"x: expected shape \(\.\.\., 7\)"):
        pad_to_dual(np.zeros((2, 6)))
    with pytest.raises(ValueError, match='arm: unknown value "middle"'):
        pad_to_dual(np.zeros(7), arm="middle")
    with pytest.raises(ValueError, match=r"x\[1, 3\] is inf"):
        pad_to_dual(np.array([np.zeros(7), [0, 0, 0, np.inf, 0, 0, 0]]))


def test_corrupt_statistics_files(tmp_path):
    p = tmp_path / "s.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match=r"s\.json: not valid JSON"):
        NormStats.load(p)
    p.write_text(
        json.dumps({"mean": [0.0], "std": [1.0], "min": [0.0], "max": [1.0], "count": [3]})
    )
    with pytest.raises(ValueError, match=r"s\.json: missing list \"q01\""):
        NormStats.load(p, quantiles=(0.01, 0.99))
    assert NormStats.load(p).quantiles == []  # lerobot's v2.1 converter writes no quantiles
    p.write_text(
        json.dumps({"mean": [0.0, 1.0], "std": [1.0], "min": [0.0], "max": [1.0], "count": [3]})
    )
    with pytest.raises(ValueError, match="std has 1 values but mean has 2"):
        NormStats.load(p)
    with pytest.raises(ValueError, match="cannot read"):
        NormStats.load(tmp_path / "missing.json")
    sk = NormStats(1).update(np.ones((3, 1))).to_dict(sketch=True)
    sk["abot_sketch"]["dims"][0]["sketch"]["counts"] = [12, [[99999, 1]]]
    with pytest.raises(ValueError, match="abot_sketch"):
        NormStats.from_dict(sk)


def test_pickling_for_spawned_workers():
    import pickle

    x = rng.normal(size=(1_000, 3))
    s = NormStats(3, quantiles=(0.01, 0.5, 0.99)).update(x)
    back = pickle.loads(pickle.dumps(s))
    assert back.to_dict() == s.to_dict() and back.quantiles == s.quantiles
    more = rng.normal(size=(100, 3))
    assert (
        back.update(more).to_dict()
        == s.merge(NormStats(3, (0.01, 0.5, 0.99)).update(more)).to_dict()
    )
    frozen = NormStats.from_dict(s.to_dict(), quantiles=(0.01, 0.5, 0.99))
    assert pickle.loads(pickle.dumps(frozen)).to_dict() == frozen.to_dict()


def test_merging_keeps_the_documented_resolution():
    """Merges re-bin to cover the data, not the whole grid: many shifted episodes stay within
    the sketch's bound of 2 bins of width range/(2^16 - 2)."""
    episodes = [rng.uniform(0, 1, size=(2_000, 1)) + 0.3 * k for k in range(40)]
    merged = NormStats(1, quantiles=(0.01, 0.25, 0.5, 0.75, 0.99)).update(episodes[0])
    for e in episodes[1:]:
        merged = merged.merge(NormStats(1, quantiles=(0.01, 0.25, 0.5, 0.75, 0.99)).update(e))
    pooled = np.concatenate(episodes)[:, 0]
    bound = 2 * (pooled.max() - pooled.min()) / (2**16 - 2)
    d = merged.to_dict()
    for q, key in [(0.01, "q01"), (0.25, "q25"), (0.5, "q50"), (0.75, "q75"), (0.99, "q99")]:
        assert abs(d[key][0] - np.quantile(pooled, q)) <= bound


def test_dims_never_counted_survive_saving_and_merging(tmp_path):
    mask = np.array([True, False, True])
    a = NormStats(3).update(rng.normal(size=(50, 3)), mask=mask)
    d = a.to_dict(sketch=True)
    assert d["count"] == [50, 0, 50] and d["mean"][1] is None and d["q01"][1] is None
    back = NormStats.from_dict(d)
    merged = back.merge(NormStats(3).update(rng.normal(size=(20, 3)), mask=mask))
    assert merged.to_dict()["count"] == [70, 0, 70] and merged.to_dict()["max"][1] is None
    plain = NormStats.from_dict(a.to_dict())  # without the sketch: normalises, masked dim -> 0
    assert normalize(np.ones((2, 3)), plain)[:, 1].tolist() == [0.0, 0.0]
    bad = a.to_dict()
    bad["mean"][0] = None
    with pytest.raises(
        abot_core.AbotError, match=r"mean\[0\] is not a finite number but count\[0\] is 50"
    ):
        NormStats.from_dict(bad)
