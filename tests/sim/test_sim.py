"""Simulated sources and the closed-loop harness: recording through lerobot's writer, conversion
with the presets, replay reproducing the recorded outcomes (the loop and the action conversion
are right), the expert through to_unified -> from_unified, and the harness's robustness."""

import json

import numpy as np
import pytest

from abot.data.convert import convert
from abot.data.lerobot_io import fixed_list, read_columns, read_info
from abot.data.source import Source
from abot.data.uniact import mix_columns
from abot.keys import META_SIM
from abot.sim import evaluate as ev
from abot.sim.record import record
from abot.sim.suites import EVAL, RECORD, episode_seed, get_suite

pytestmark = pytest.mark.slow  # the simulator or whole commands, end to end

MW_TASKS = ("reach-v3", "drawer-open-v3", "push-v3")


@pytest.fixture(scope="module")
def metaworld_rec(tmp_path_factory):
    out = tmp_path_factory.mktemp("mw") / "rec"
    record("metaworld", MW_TASKS[:2], 2, out, size=48, seed=3, workers=2, progress=False)
    return out


@pytest.fixture(scope="module")
def aloha_rec(tmp_path_factory):
    out = tmp_path_factory.mktemp("al") / "rec"
    record(
        "aloha",
        ["transfer-cube", "insertion"],
        2,
        out,
        size=48,
        seed=1,
        keep_failures=True,
        workers=2,
        progress=False,
    )
    return out


def replay_metaworld():
    return ev.Replay.from_dataset(_paths["metaworld"])


def replay_aloha():
    return ev.Replay.from_dataset(_paths["aloha"])


_paths = {}


def test_metaworld_recording_is_a_lerobot_dataset_that_converts(metaworld_rec, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("abot/rec", root=metaworld_rec)
    meta = json.loads((metaworld_rec / META_SIM).read_text())
    assert ds.num_episodes == len(meta["episodes"]) == 4 and meta["failed_left_out"] == 0
    assert read_info(metaworld_rec)["fps"] == 80
    item = ds[0]
    assert item["observation.state"].shape == (39,) and item["action"].shape == (4,)
    assert item["observation.images.corner"].shape == (3, 48, 48)
    assert item["task"] == "move the gripper to the goal"
    assert {e["task"] for e in meta["episodes"]} == set(MW_TASKS[:2])
    out = tmp_path / "uni"
    report = convert(
        [Source.from_preset("metaworld", metaworld_rec)], out, workers=1, progress=False
    )
    assert report.to_dict()["datasets"]["rec"]["kept"] == 4
    u = fixed_list(mix_columns(out, ["action"]), "action")
    a = fixed_list(read_columns(metaworld_rec, ["action"]), "action")
    # Base-frame position deltas under a fixed orientation R = rotvec (0, pi/2, 0): R^T 0.01 a.
    from scipy.spatial.transform import Rotation

    r = Rotation.from_rotvec([0, np.pi / 2, 0])
    assert np.abs(u[:, 7:10] - r.inv().apply(0.01 * a[:, :3])).max() <= 1e-12
    assert np.abs(u[:, 13] - (a[:, 3] + 1) / 2).max() <= 1e-12 and (u[:, 10:13] == 0).all()


def test_recording_is_deterministic_per_seed(tmp_path):
    a = record(
        "metaworld", ["push-v3"], 1, tmp_path / "a", cameras=[], seed=5, workers=1, progress=False
    )
    b = record(
        "metaworld", ["push-v3"], 1, tmp_path / "b", cameras=[], seed=5, workers=1, progress=False
    )
    ta = read_columns(tmp_path / "a", ["action", "observation.state"])
    tb = read_columns(tmp_path / "b", ["action", "observation.state"])
    assert ta.equals(tb) and a["episodes"] == b["episodes"]
    with pytest.raises(ValueError, match="already exists"):
        record("metaworld", ["push-v3"], 1, tmp_path / "a", cameras=[], progress=False)
    with pytest.raises(ValueError, match=r"unknown metaworld tasks \['fly-v3'\]"):
        record("metaworld", ["fly-v3"], 1, tmp_path / "c", progress=False)


def test_aloha_recording_converts_with_its_preset(aloha_rec, tmp_path):
    meta = json.loads((aloha_rec / META_SIM).read_text())
    assert {e["task"] for e in meta["episodes"]} == {"transfer-cube", "insertion"}
    out = tmp_path / "uni"
    convert([Source.from_preset("aloha_ee", aloha_rec)], out, workers=1, progress=False)
    a = fixed_list(read_columns(aloha_rec, ["action"]), "action")
    s = fixed_list(read_columns(aloha_rec, ["observation.state"]), "observation.state")
    u = fixed_list(mix_columns(out, ["action"]), "action")
    from scipy.spatial.transform import Rotation

    for o, k in ((0, 0), (8, 7)):  # left, right: absolute targets -> ee-frame steps (scipy)
        r = Rotation.from_quat(s[:, o + 3 : o + 7], scalar_first=True)
        assert (
            np.abs(u[:, k : k + 3] - r.inv().apply(a[:, o : o + 3] - s[:, o : o + 3])).max() <= 1e-9
        )
        goal = Rotation.from_quat(a[:, o + 3 : o + 7], scalar_first=True)
        assert np.abs(u[:, k + 3 : k + 6] - (r.inv() * goal).as_rotvec()).max() <= 1e-9
        assert np.abs(u[:, k + 6] - (1 - a[:, o + 7])).max() <= 1e-12


@pytest.mark.parametrize("suite", ["metaworld", "aloha"])
def test_replaying_recorded_actions_reproduces_the_recorded_outcomes(
    suite, metaworld_rec, aloha_rec, tmp_path
):
    root = metaworld_rec if suite == "metaworld" else aloha_rec
    _paths[suite] = root
    meta = json.loads((root / META_SIM).read_text())
    tasks = tuple(sorted({e["task"] for e in meta["episodes"]}))
    per_task = max(e["index"] for e in meta["episodes"]) + 1
    cfg = ev.EvalConfig(suite, tasks, per_task, seed=meta["seed"], execute=1, purpose=RECORD)
    factory = replay_metaworld if suite == "metaworld" else replay_aloha
    summary = ev.evaluate(cfg, factory, tmp_path / "ev", workers=1, progress=False)
    got = {
        (r["task"], r["episode"]): r
        for r in map(json.loads, (tmp_path / "ev" / ev.RESULTS).read_text().splitlines())
    }
    for e in meta["episodes"]:
        r = got[e["task"], e["index"]]
        assert r["seed"] == e["seed"]
        assert r["success"] == e["success"], (e, r)
        if e["success"]:  # solved no later than when it was recorded
            assert r["steps"] <= e["length"]
    assert summary["overall"]["episodes"] == len(meta["episodes"])


def test_expert_through_the_unified_space_keeps_its_success(tmp_path):
    spec = Source.from_preset("metaworld", ".").spec
    cfg = ev.EvalConfig("metaworld", MW_TASKS, 5, seed=11, execute=1)
    native = ev.evaluate(cfg, ev.Expert, tmp_path / "native", workers=2, progress=False)
    import functools

    through = functools.partial(ev.unified_wrapper, ev.Expert, spec)
    unified = ev.evaluate(cfg, through, tmp_path / "unified", workers=2, progress=False)
    n, u = native["overall"]["rate"], unified["overall"]["rate"]
    assert n >= 0.9 and u >= 0.95 * n, (native, unified)


def test_aloha_expert_through_the_unified_space_keeps_its_success(tmp_path):
    import functools

    from abot_core.codec import from_unified, to_unified

    spec = Source.from_preset("aloha_ee", ".").spec
    cfg = ev.EvalConfig("aloha", ("transfer-cube", "insertion"), 3, seed=2, execute=1)
    native = ev.evaluate(cfg, ev.Expert, tmp_path / "n", workers=2, progress=False)
    through = functools.partial(ev.unified_wrapper, ev.Expert, spec)
    unified = ev.evaluate(cfg, through, tmp_path / "u", workers=2, progress=False)
    n, u = native["overall"]["rate"], unified["overall"]["rate"]
    assert n >= 0.8 and u >= 0.95 * n, (native, unified)
    # Contact physics is chaotic, so single outcomes may differ; the actions themselves come
    # back to 1e-9 along a whole expert rollout.
    env = get_suite("aloha").make("insertion", 5)
    state, expert, worst = env.reset(), None, 0.0
    expert = env.expert()
    for _ in range(120):
        a = expert(state)
        u1, _ = to_unified(a[None], state[None], spec)
        back = from_unified(u1, state[None], spec)[0]
        q, qb = a[[3, 4, 5, 6, 11, 12, 13, 14]], back[[3, 4, 5, 6, 11, 12, 13, 14]]
        sign = np.sign(q[[0, 4]] * qb[[0, 4]]).repeat(4)  # q and -q are one rotation
        worst = max(
            worst,
            np.abs(np.delete(a - back, [3, 4, 5, 6, 11, 12, 13, 14])).max(),
            np.abs(q - sign * qb).max(),
        )
        state, _ = env.step(a)
    assert worst <= 1e-9


class Crashing:
    def reset(self, task, instruction, seed):
        self.t = 0

    def act(self, observation):
        self.t += 1
        if self.t > 3:
            raise RuntimeError("boom")
        return np.zeros((1, 4))


class NaNs(Crashing):
    def act(self, observation):
        return np.full((2, 4), np.nan)


class WrongShape(Crashing):
    def act(self, observation):
        return np.zeros((1, 5))


class Slow(Crashing):
    def act(self, observation):
        import time

        time.sleep(0.05)
        return np.zeros((1, 4))


def test_faulty_policies_fail_their_episode_with_a_reason_and_runs_resume(tmp_path):
    cfg = ev.EvalConfig("metaworld", ("reach-v3",), 1, execute=1)
    reasons = {}
    for name, policy in (("crash", Crashing), ("nan", NaNs), ("shape", WrongShape)):
        s = ev.evaluate(cfg, policy, tmp_path / name, workers=1, progress=False)
        assert s["overall"]["successes"] == 0
        reasons[name] = next(iter(s["overall"]["failures"]))
    assert reasons == {
        "crash": "policy raised RuntimeError: boom",
        "nan": "policy returned non-finite actions",
        "shape": "policy returned shape (1, 5), expected (K, 4)",
    }
    slow = ev.EvalConfig("metaworld", ("reach-v3",), 1, execute=1, time_limit=0.3)
    s = ev.evaluate(slow, Slow, tmp_path / "slow", workers=1, progress=False)
    assert next(iter(s["overall"]["failures"])) == "time limit of 0.3 s"
    # Resume: a longer run into the same folder only adds the missing episodes.
    more = ev.EvalConfig("metaworld", ("reach-v3",), 3, execute=1)
    ev.evaluate(more, ev.Expert, tmp_path / "crash", workers=1, progress=False)
    lines = (tmp_path / "crash" / ev.RESULTS).read_text().splitlines()
    assert len(lines) == 3 and not json.loads(lines[0])["success"]


def test_wilson_interval_and_seed_streams():
    lo, hi = ev.wilson(5, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.2366, 0.7634)  # textbook values
    lo, hi = ev.wilson(0, 10)
    assert lo == 0.0 and round(hi, 4) == 0.2775
    assert ev.wilson(10, 10)[1] == pytest.approx(1.0)
    for task in get_suite("metaworld").default_tasks:
        rec = {episode_seed(0, RECORD, task, i) for i in range(200)}
        evs = {episode_seed(0, EVAL, task, i) for i in range(200)}
        assert not rec & evs and len(rec) == 200


def test_all_fifty_metaworld_tasks_have_an_expert_and_a_clean_instruction():
    from metaworld.policies import ENV_POLICY_MAP

    from abot.data.cleaning import CleaningConfig, check_instruction
    from abot.sim import metaworld_suite as mw

    assert set(mw.INSTRUCTIONS) == set(ENV_POLICY_MAP) and len(mw.INSTRUCTIONS) == 50
    assert not set(mw.TRAIN_TASKS) & set(mw.HELDOUT_TASKS) and len(mw.TRAIN_TASKS) == 10
    cfg = CleaningConfig()
    for task, text in mw.INSTRUCTIONS.items():
        v = check_instruction(text, cfg)
        assert v.text == text, (task, v)  # kept unchanged by our own cleaning rules


def test_unavailable_rendering_says_what_to_install(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "bogus"}
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "abot",
            "sim",
            "record",
            "--suite",
            "metaworld",
            "--tasks",
            "reach-v3",
            "--episodes",
            "1",
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert run.returncode == 2, run.stderr[-2000:]
    assert "MUJOCO_GL='bogus' is not one of egl, osmesa, glfw" in run.stderr
    assert "apt-get install -y libosmesa6" in run.stderr


def test_goal_marker_is_visible_at_64_pixels_and_changes_no_physics():
    import warnings

    import metaworld

    from abot.sim import metaworld_suite as mw
    from abot.sim.render import Renderer

    env = mw.MetaWorldEnv("reach-v3", 3)
    obs = env.reset()
    model, data = env.physics
    goal = model.site("goal").id
    assert model.site_size[goal, 0] == mw.GOAL_MARKER_RADIUS
    # The marker's pixels: the topview image with the marker hidden differs from the one with it.
    r = Renderer(model, 64)
    shown = r.render(data, "topview").astype(int)
    rgba = model.site_rgba[goal].copy()
    model.site_rgba[goal, 3] = 0.0
    hidden = r.render(data, "topview").astype(int)
    model.site_rgba[goal] = rgba
    r.close()
    assert (np.abs(shown - hidden).sum(-1) > 60).sum() >= 9  # ≥ 3×3 pixels

    # MetaWorld's own env with the same seed steps through the same states.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bench = metaworld.MT1("reach-v3", seed=3)
    ref = bench.train_classes["reach-v3"]()
    ref.set_task(bench.train_tasks[0])
    ref._freeze_rand_vec, ref.seeded_rand_vec = False, True
    ref.seed(3)
    ref_obs = np.asarray(ref.reset()[0])
    assert ref.model.site_size[ref.model.site("goal").id, 0] < mw.GOAL_MARKER_RADIUS
    np.testing.assert_array_equal(obs, ref_obs)
    act = env.expert()
    for _ in range(40):
        a = act(obs)
        obs, _ = env.step(a)
        ref_obs = np.asarray(ref.step(np.clip(a, -1, 1))[0])
        np.testing.assert_array_equal(obs, ref_obs)


def test_first_frame_shows_the_goal_and_the_reach_expert_lands_its_tool_centre_point():
    import warnings

    from metaworld.policies import ENV_POLICY_MAP

    from abot.sim import metaworld_suite as mw

    env = mw.MetaWorldEnv("reach-v3", 3)
    env.reset()
    model, data = env.physics
    # The rendered goal (site_xpos) is this episode's, before any step.
    np.testing.assert_array_equal(data.site_xpos[model.site("goal").id], env.env._target_pos)

    def settle(task, make_act):
        env = mw.MetaWorldEnv(task, 3)
        obs, solved, act = env.reset(), False, make_act(env)
        for _ in range(150):
            obs, ok = env.step(act(obs))
            solved |= ok
        return np.linalg.norm(env.env.tcp_center - env.env._target_pos), solved

    raw = ENV_POLICY_MAP["reach-v3"]()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d_raw, _ = settle("reach-v3", lambda env: lambda obs: np.clip(raw.get_action(obs), -1, 1))
    d_ours, solved = settle("reach-v3", mw.MetaWorldEnv.expert)
    # MetaWorld's policy brings the hand to the goal and leaves the tcp 4.5 cm off (threshold
    # 5 cm); ours brings the tcp there.
    assert 0.04 < d_raw < 0.05 and d_ours < 0.01 and solved, (d_raw, d_ours)
    d_wall, solved = settle("reach-wall-v3", mw.MetaWorldEnv.expert)  # scored at the tcp too
    assert d_wall < 0.01 and solved, d_wall


def test_recorded_states_are_the_observations_and_noise_perturbs_only_what_is_executed(tmp_path):
    from abot.sim.metaworld_suite import MetaWorldEnv
    from abot.sim.record import rollout

    task, seed = "door-open-v3", episode_seed(3, RECORD, "door-open-v3", 0)

    def replay(actions):
        env = MetaWorldEnv(task, seed)
        states = [env.reset()]
        for a in actions[:-1]:
            states.append(env.step(a)[0])
        return np.array(states)

    # MetaWorld's door experts shift the door's position in the array they are given; the
    # recorded states must still be what the env observed, step by step.
    clean = rollout("metaworld", task, 0, seed, [], 48)
    assert clean.solved
    np.testing.assert_array_equal(replay(clean.actions), clean.states)

    record(
        "metaworld",
        [task],
        1,
        tmp_path / "n",
        cameras=[],
        seed=3,
        noise=0.3,
        workers=1,
        progress=False,
    )
    table = read_columns(tmp_path / "n", ["action", "observation.state"])
    actions, states = fixed_list(table, "action"), fixed_list(table, "observation.state")
    meta = json.loads((tmp_path / "n" / META_SIM).read_text())
    assert meta["noise"] == 0.3 and meta["episodes"][0]["seed"] == seed
    # The labels are the expert's actions at the states it was in ...
    expert = MetaWorldEnv(task, seed).expert()
    np.testing.assert_array_equal(np.array([expert(s) for s in states]), actions)
    # ... but what ran was perturbed: the path left the clean one, and replaying the labels
    # does not reproduce it.
    n = min(len(states), len(clean.states))
    assert not np.allclose(states[:n], clean.states[:n])
    assert np.abs(replay(actions) - states)[:, :3].max() > 1e-3
    again = rollout("metaworld", task, 0, seed, [], 48, noise=0.3)
    np.testing.assert_array_equal(again.states, states)  # deterministic per seed

    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="noise must be a finite std >= 0"):
            record("metaworld", [task], 1, tmp_path / "bad", noise=bad, progress=False)
    with pytest.raises(ValueError, match="noise: the aloha experts"):
        record("aloha", None, 1, tmp_path / "bad", noise=0.1, progress=False)
