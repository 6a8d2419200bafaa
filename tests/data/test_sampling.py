"""Sampling strategies (exact probabilities against hand-computed ones), determinism, epochs,
DDP streams, resume, the validation split and the sampling-report figures."""

import numpy as np
import pytest

from abot.cli import main
from abot.data.sampling import (
    FrameIndex,
    FrameSampler,
    coverage,
    frame_probabilities,
    gini,
    group_shares,
    lorenz,
)
from abot.data.split import SplitRule, validation_episodes


def make_index():
    """Dataset 0 (single-arm, embodiment 0): 4 episodes of task 0 (10 frames) and 1 of task 1
    (30 frames). Dataset 1 (dual-arm, embodiment 1): 2 episodes of task 2 (5 frames)."""
    eps = [(0, 0, 0, 10, True)] * 4 + [(0, 0, 1, 30, True)] + [(1, 1, 2, 5, False)] * 2
    rows = []
    for e, (d, emb, task, n, single) in enumerate(eps):
        rows += [(e, d, emb, task, single)] * n
    a = np.array(rows, dtype=object)
    return FrameIndex(
        episode=a[:, 0].astype(np.int64),
        dataset=a[:, 1].astype(np.int64),
        embodiment=a[:, 2].astype(np.int64),
        task=a[:, 3].astype(np.int64),
        single_arm=a[:, 4].astype(bool),
        dataset_names=("oxe", "robocoin"),
    )


IDX = make_index()


def episode_mass(p):
    return {int(e): float(p[IDX.episode == e].sum()) for e in np.unique(IDX.episode)}


def test_strategies_give_the_hand_computed_probabilities():
    n = len(IDX.episode)
    assert np.allclose(frame_probabilities(IDX, "frame"), 1 / n)
    traj = frame_probabilities(IDX, "trajectory")
    assert np.allclose(list(episode_mass(traj).values()), 1 / 7)
    task = episode_mass(frame_probabilities(IDX, "task"))
    assert np.allclose([task[e] for e in range(4)], 1 / 3 / 4) and np.isclose(task[4], 1 / 3)
    assert np.isclose(task[5], 1 / 6)
    emb = episode_mass(frame_probabilities(IDX, "embodiment"))
    assert np.allclose([emb[e] for e in range(5)], 1 / 2 / 5) and np.isclose(emb[6], 1 / 4)
    # Within an episode every frame is equally likely.
    p = frame_probabilities(IDX, "task")
    assert np.allclose(p[IDX.episode == 4], 1 / 3 / 30)


def test_multilevel_fixes_the_single_arm_share_then_weights_then_tasks():
    p = frame_probabilities(IDX, "multilevel", single_arm_share=0.7)
    assert np.isclose(p[IDX.single_arm].sum(), 0.7)
    m = episode_mass(p)
    assert np.isclose(m[4], 0.7 / 2) and np.isclose(m[0], 0.7 / 2 / 4)  # task-uniform inside
    inner = episode_mass(frame_probabilities(IDX, "multilevel", inner="trajectory"))
    assert np.isclose(inner[4], 0.5 / 5)
    no_dual = frame_probabilities(IDX, "multilevel", dataset_weights={"oxe": 1.0})
    assert np.isclose(no_dual[IDX.single_arm].sum(), 1.0)  # an empty group gives its share away
    free = frame_probabilities(
        IDX, "multilevel", dataset_weights={"oxe": 1, "robocoin": 3}, single_arm_share=None
    )
    assert np.isclose(free[IDX.dataset == 1].sum(), 0.75)
    keep = IDX.episode != 4
    held = frame_probabilities(IDX, "multilevel", keep=keep)
    assert held[~keep].sum() == 0 and np.isclose(held[IDX.single_arm].sum(), 0.5)
    with pytest.raises(ValueError, match=r"dataset_weights names \['bridge'\] not in the mix"):
        frame_probabilities(IDX, "multilevel", dataset_weights={"bridge": 1})
    with pytest.raises(ValueError, match="single_arm_share must be in"):
        frame_probabilities(IDX, "multilevel", single_arm_share=1.5)
    with pytest.raises(ValueError, match="strategy must be"):
        frame_probabilities(IDX, "uniform")


def test_sampler_is_deterministic_epoch_aware_and_matches_its_probabilities():
    p = frame_probabilities(IDX, "task")
    s = FrameSampler(p, num_samples=200_000, seed=1)
    a = np.array(list(s))
    assert np.array_equal(a, np.array(list(FrameSampler(p, num_samples=200_000, seed=1))))
    s.set_epoch(1)
    assert not np.array_equal(a, np.array(list(s)))
    freq = np.bincount(a, minlength=len(p)) / len(a)
    # 200k draws: each task's share within 5 standard errors.
    for t in range(3):
        share, want = freq[IDX.task == t].sum(), p[IDX.task == t].sum()
        assert abs(share - want) <= 5 * np.sqrt(want * (1 - want) / len(a))


def test_ddp_ranks_take_disjoint_positions_of_one_stream():
    p = frame_probabilities(IDX, "trajectory")
    whole = FrameSampler(p, num_samples=3000, seed=4, world_size=1).draws(2)
    ranks = [
        FrameSampler(p, num_samples=1000, seed=4, rank=r, world_size=3).draws(2) for r in range(3)
    ]
    assert np.array_equal(np.stack(ranks, axis=1).reshape(-1), whole)
    with pytest.raises(ValueError, match="need 0 <= rank < world_size"):
        FrameSampler(p, rank=3, world_size=3)


def test_sampler_resumes_mid_epoch():
    p = frame_probabilities(IDX, "frame")
    s = FrameSampler(p, num_samples=50, seed=9)
    s.set_epoch(3)
    it = iter(s)
    head = [next(it) for _ in range(20)]
    state = s.state_dict()
    fresh = FrameSampler(p, num_samples=50, seed=0)
    fresh.load_state_dict(state)
    assert head + list(fresh) == list(s.draws(3))
    with pytest.raises(ValueError, match=r"probabilities\[2\] = -1.0: expected finite and >= 0"):
        FrameSampler(np.array([1.0, 1.0, -1.0]))


def test_diagnostics():
    assert gini(np.full(10, 0.1)) == pytest.approx(0.0, abs=1e-12)
    assert gini(np.array([0, 0, 0, 1.0])) == pytest.approx(0.75)
    x, y = lorenz(np.array([0.5, 0.25, 0.25]))
    assert x.tolist() == [0, 1 / 3, 2 / 3, 1] and np.allclose(y, [0, 0.25, 0.5, 1])
    s = np.array([0.5, 0.5])
    assert np.allclose(coverage(s, np.array([1, 2])), [1, 1.5])
    assert group_shares(frame_probabilities(IDX, "embodiment"), IDX.embodiment) == pytest.approx(
        {0: 0.5, 1: 0.5}
    )


def test_validation_split_rules():
    eps = validation_episodes(
        IDX, {"oxe": SplitRule("random", 2), "robocoin": SplitRule("per_task", 1)}, seed=0
    )
    assert eps.tolist() == sorted(eps.tolist()) and len(eps) == 3
    assert set(eps) <= set(range(7)) and len(set(eps) & {5, 6}) == 1
    assert np.array_equal(
        eps,
        validation_episodes(
            IDX, {"oxe": SplitRule("random", 2), "robocoin": SplitRule("per_task", 1)}, seed=0
        ),
    )
    others = {
        tuple(validation_episodes(IDX, {"oxe": SplitRule("random", 2)}, seed=s)) for s in range(10)
    }
    assert len(others) > 1  # the seed matters
    per_task = validation_episodes(
        IDX, {"oxe": SplitRule("per_task", 1), "robocoin": SplitRule("random", 0)}
    )
    assert len(per_task) == 1 and per_task[0] in range(
        4
    )  # task 1 has a single episode: kept for training
    per_emb = validation_episodes(
        IDX, {"oxe": SplitRule("per_embodiment", 10), "robocoin": SplitRule("random", 0)}
    )
    assert len(per_emb) == 4  # never the last episode of a group
    keep = ~IDX.restrict(eps)
    assert frame_probabilities(IDX, "task", keep=keep)[~keep].sum() == 0
    with pytest.raises(ValueError, match="SplitRule.kind must be one of"):
        SplitRule("per_scene", 1)


def test_sampling_report_pngs(mix, tmp_path):
    out, _ = mix
    assert main(["sampling-report", str(out), "--out", str(tmp_path / "rep")]) == 0
    for name in ("embodiment_share", "skill_rank", "lorenz", "coverage"):
        png = tmp_path / "rep" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def long_tailed_mix(seed=0):
    """Like the report's OXE / AgiBot-Beta / RoboCoin mix: a large single-arm set, a large
    dual-arm set of one embodiment with Zipf-distributed tasks, and a small dual-arm set with
    many embodiments and tasks."""
    rng = np.random.default_rng(seed)
    rows, e = [], 0
    plan = [
        (0, [0, 1, 2], 60, 400, True),
        (1, [3], 40, 600, False),
        (2, list(range(4, 12)), 80, 120, False),
    ]
    task0 = 0
    for d, embs, n_tasks, n_eps, single in plan:
        zipf = 1 / np.arange(1, n_tasks + 1) ** 1.2
        for _ in range(n_eps):
            t = task0 + rng.choice(n_tasks, p=zipf / zipf.sum())
            rows += [(e, d, int(rng.choice(embs)), t, single)] * int(rng.integers(20, 60))
            e += 1
        task0 += n_tasks
    a = np.array(rows)
    return FrameIndex(
        episode=a[:, 0],
        dataset=a[:, 1],
        embodiment=a[:, 2],
        task=a[:, 3],
        single_arm=a[:, 4].astype(bool),
        dataset_names=("oxe", "agibot", "robocoin"),
    )


def test_report_on_a_long_tailed_mix_shows_the_reports_ordering(tmp_path):
    from abot.data.sampling_report import write_report

    idx = long_tailed_mix()
    files = write_report(idx, [f"emb{i}" for i in range(12)], tmp_path / "rep")
    assert len(files) == 4
    dual = ~idx.single_arm
    sub = FrameIndex(
        idx.episode[dual],
        idx.dataset[dual],
        idx.embodiment[dual],
        idx.task[dual],
        idx.single_arm[dual],
    )
    g = {
        s: gini(np.array(list(group_shares(frame_probabilities(sub, s), sub.task).values())))
        for s in ("trajectory", "task", "embodiment")
    }
    # The report's finding on bimanual data: task-uniform is the least concentrated over skills.
    assert g["task"] < g["trajectory"] and g["task"] < g["embodiment"]
