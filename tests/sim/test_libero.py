"""The LIBERO suite: scripted episodes on the shipped init states judged by LIBERO's own goal
check, a recording in the published port's schema that converts with the ``libero`` preset to
the unified actions scipy predicts and replays through the unified space, frames oriented as
robosuite's rotated by 180 degrees, and the state's axis-angle as robosuite computes it."""

import dataclasses
import functools
import json

import numpy as np
import pytest

from abot.data.convert import convert
from abot.data.lerobot_io import fixed_list, read_columns, read_info
from abot.data.source import Source
from abot.data.uniact import mix_columns
from abot.keys import META_SIM
from abot.sim import evaluate as ev
from abot.sim import libero_suite as lb
from abot.sim.record import record
from abot.sim.suites import RECORD, get_suite

lb.require()  # robosuite warns on import, which the test settings turn into errors

OBJECT_TASK = "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"
BOWL_TASK = "libero_goal/put_the_bowl_on_the_plate"


@pytest.fixture(scope="module")
def libero_rec(tmp_path_factory):
    out = tmp_path_factory.mktemp("lb") / "rec"
    # In this process (workers=1): the env is built once and kept for every later episode.
    record("libero", [BOWL_TASK], 2, out, cameras=[], seed=2, workers=1, progress=False)
    return out


def test_axis_angle_is_robosuites():
    from robosuite.utils.transform_utils import quat2axisangle

    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    # w < 0 included: robosuite then returns angles above pi, and so must the state.
    q = np.vstack([q, [[1, 0, 0, 0], [0, 0, 0, 1], [0.999, -0.027, -0.023, -0.006]]])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for x in q:
        assert np.abs(lb.axis_angle(x) - quat2axisangle(x.copy())).max() <= 1e-12


def test_tasks_goals_and_perturbed_variants():
    suite = get_suite("libero")
    assert len(lb.SCRIPTED) >= 10 and set(lb.SCRIPTED) <= set(suite.tasks)
    assert len({t.split("/")[0] for t in lb.SCRIPTED}) >= 3
    for base in lb.SUITES:
        assert sum(t.startswith(base + "/") for t in suite.tasks) == 10
    text = "(define (problem p) (:goal (And (In soup_1 basket_1_contain_region) (On a_1 b_1))))"
    assert lb.goal_placements(text) == [("soup_1", "basket_1_contain_region"), ("a_1", "b_1")]
    assert lb.goal_placements("(define (:goal (And (Open drawer_1) (On a_1 b_1))))") == []
    for p in lb.PERTURBATIONS:
        t = lb.perturbed(BOWL_TASK, p)
        assert t.startswith("libero_goal_") and t in suite.tasks
    # The language and task variants bring their own instruction; the others keep LIBERO's.
    said = {p: lb.instruction(lb.perturbed(BOWL_TASK, p)) for p in lb.PERTURBATIONS}
    assert said["positions"] == said["objects"] == "put the bowl on the plate"
    assert said["language"] != "put the bowl on the plate" != said["task"]
    with pytest.raises(ValueError, match="perturbation 'lighting'"):
        lb.perturbed(BOWL_TASK, "lighting")
    with pytest.raises(ValueError, match="unknown LIBERO task 'libero_goal/fly'"):
        lb.LiberoEnv("libero_goal/fly", 0)
    assert lb.goal_placements(lb._bddl("libero_goal/turn_on_the_stove")[1]) == []
    assert lb.goal_placements(lb._bddl(lb.SCRIPTED[-1])[1]) == [
        ("cream_cheese_1", "basket_1_contain_region"),
        ("butter_1", "basket_1_contain_region"),
    ]


@pytest.mark.slow
def test_libero_recording_is_the_ports_schema_and_converts_to_scipys_unified_actions(
    libero_rec, tmp_path
):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from scipy.spatial.transform import Rotation

    ds = LeRobotDataset("abot/rec", root=libero_rec)
    meta = json.loads((libero_rec / META_SIM).read_text())
    assert ds.num_episodes == 2 and meta["failed_left_out"] == 0
    assert read_info(libero_rec)["fps"] == 20
    item = ds[0]
    assert item["observation.state"].shape == (8,) and item["action"].shape == (7,)
    assert item["task"] == "put the bowl on the plate"
    out = tmp_path / "uni"
    # Recorded without cameras, so the preset's two views are not there to keep.
    src = dataclasses.replace(Source.from_preset("libero", libero_rec), cameras={})
    report = convert([src], out, workers=1, progress=False)
    assert report.to_dict()["datasets"]["rec"]["kept"] == 2
    u = fixed_list(mix_columns(out, ["action"]), "action")
    a = fixed_list(read_columns(libero_rec, ["action"]), "action")
    s = fixed_list(read_columns(libero_rec, ["observation.state"]), "observation.state")
    # World-frame OSC steps (0.05 m, 0.5 rad per unit) seen from the hand: R^T dp, R^T dr.
    r = Rotation.from_rotvec(np.array(s[:, 3:6]))
    assert np.abs(u[:, 7:10] - r.inv().apply(0.05 * a[:, :3])).max() <= 1e-9
    assert np.abs(u[:, 10:13] - r.inv().apply(0.5 * a[:, 3:6])).max() <= 1e-9
    assert np.abs(u[:, 13] - (a[:, 6] + 1) / 2).max() <= 1e-12


@pytest.mark.slow
def test_libero_replay_through_the_unified_space_reproduces_the_recording(libero_rec, tmp_path):
    meta = json.loads((libero_rec / META_SIM).read_text())
    cfg = ev.EvalConfig("libero", (BOWL_TASK,), 2, seed=meta["seed"], execute=1, purpose=RECORD)
    spec = Source.from_preset("libero", ".").spec
    replay = functools.partial(ev.Replay.from_dataset, str(libero_rec))
    through = functools.partial(ev.unified_wrapper, replay, spec)
    summary = ev.evaluate(cfg, through, tmp_path / "ev", workers=1, progress=False)
    assert summary["overall"]["successes"] == 2, summary
    lengths = {e["index"]: e["length"] for e in meta["episodes"]}
    for line in (tmp_path / "ev" / ev.RESULTS).read_text().splitlines():
        r = json.loads(line)
        assert r["steps"] <= lengths[r["episode"]]


@pytest.mark.slow
def test_expert_solves_shipped_init_states_by_liberos_own_check(tmp_path):
    cfg = ev.EvalConfig("libero", (OBJECT_TASK,), 2, seed=0, execute=1)
    summary = ev.evaluate(cfg, ev.Expert, tmp_path / "ev", workers=1, progress=False)
    assert summary["overall"]["successes"] == 2, summary
    # Episode i starts from init state i, whatever the seed.
    env = lb.LiberoEnv(OBJECT_TASK, 123, 1)
    env.reset()
    states = lb._benchmarks()["libero_object"].get_task_init_states(0)
    assert lb._lookup(OBJECT_TASK) == ("libero_object", 0)
    np.testing.assert_array_equal(env._init, states[1])


@pytest.mark.slow
def test_rendered_frames_are_robosuites_rotated_by_180_degrees():
    from libero.libero.envs import OffScreenRenderEnv

    from abot.sim.render import Renderer

    env = lb.LiberoEnv(BOWL_TASK, 0, 0)
    env.reset()
    peer = OffScreenRenderEnv(
        bddl_file_name=env.bddl, camera_heights=64, camera_widths=64, hard_reset=False
    )
    try:
        peer.seed(0)
        peer.reset()
        obs = peer.set_init_state(env.env.get_sim_state())
        r = Renderer(env.physics[0], 64)
        for cam in lb.CAMERAS:
            ours = r.render(env.physics[1], cam).astype(float)
            raw = obs[f"{cam}_image"].astype(float)
            # Shadows and anti-aliasing differ; the orientation must be unmistakable.
            err = {
                k: np.abs(ours - v).mean()
                for k, v in {
                    "rot180": raw[::-1, ::-1],
                    "raw": raw,
                    "vflip": raw[::-1],
                    "hflip": raw[:, ::-1],
                }.items()
            }
            assert min(err, key=err.__getitem__) == "rot180", (cam, err)
            assert err["rot180"] < 0.5 * min(v for k, v in err.items() if k != "rot180"), err
        r.close()
    finally:
        peer.close()
