"""`abot serve`: openpi's own client against our server, bad requests, tokens, several clients,
and a simulated closed loop through the server that matches the in-process one."""

import json
import threading
import urllib.error
import urllib.request
from types import SimpleNamespace

import numpy as np
import pytest

from abot.policy.config import DataConfig, LogConfig, OptimConfig, PolicyConfig, TrainConfig
from abot.policy.inference import TrainedPolicy
from abot.serve import Background, PolicyServer, RemotePolicy, observation, packb, unpackb


@pytest.fixture(scope="module")
def ckpt(mw_uniact, tmp_path_factory):
    from abot.policy.train import train

    cfg = TrainConfig(
        out=str(tmp_path_factory.mktemp("serve") / "run"),
        policy=PolicyConfig(size="tiny", k_draws=1),
        data=DataConfig(path=str(mw_uniact), batch_size=8),
        optim=OptimConfig(max_steps=2, warmup=1),
        log=LogConfig(val_frames=8, progress=False),
    )
    return train(cfg)


def _obs(seed=0):
    rng = np.random.default_rng(seed)
    state = np.zeros(39)
    state[:4] = [0.0, 0.6, 0.2, 1.0]
    image = rng.integers(0, 255, (48, 48, 3), dtype=np.uint8)
    return {"state": state, "instruction": "reach the goal", "images": {"corner": image}}


def test_openpi_client_gets_the_in_process_actions(ckpt):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    expected = TrainedPolicy(ckpt, steps=2, seed=3).predict(_obs())
    with Background(PolicyServer(TrainedPolicy(ckpt, steps=2, seed=3), port=0)) as srv:
        client = WebsocketClientPolicy(host="127.0.0.1", port=srv.port)
        meta = client.get_server_metadata()
        assert (meta["action_dim"], meta["state_dim"], meta["horizon"]) == (4, 39, 16)
        assert meta["image_keys"] == ["corner"] and meta["embodiment"] == "sawyer_metaworld"
        first = client.infer(_obs())
        np.testing.assert_array_equal(first["actions"], expected)  # one session, one stream
        assert first["actions"].shape == (16, 4) and first["unified_actions"].shape == (16, 14)
        assert first["server_timing"]["infer_ms"] > 0 and "prev_total_ms" not in first
        second = client.infer(_obs())
        assert second["server_timing"]["prev_total_ms"] >= first["server_timing"]["infer_ms"]
        assert not np.array_equal(second["actions"], first["actions"])  # the noise moves on
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=10) as r:
            assert r.status == 200 and r.read() == b"OK\n"


def test_bad_requests_get_a_reason_and_the_server_keeps_serving(ckpt):
    from websockets.exceptions import ConnectionClosedError
    from websockets.sync.client import connect

    server = PolicyServer(TrainedPolicy(ckpt, steps=2), port=0, max_bytes=1 << 16)
    with Background(server) as srv:
        other = connect(srv.uri)
        unpackb(other.recv())
        ws = connect(srv.uri)
        unpackb(ws.recv())
        bad_state = {**_obs(), "state": np.zeros(7)}
        no_image = {"state": _obs()["state"], "instruction": "x"}
        for message, why in (
            (b"\xc1 not msgpack", "ValueError: not a msgpack message"),
            ("text", "send observations as binary msgpack frames"),
            (packb([1, 2]), "observation: a map of keys to values, got list"),
            (packb(bad_state), "state: 39 finite values expected, got shape (7,)"),
            (packb(no_image), "observation lacks the images ['corner']"),
            (packb({**_obs(), "images": {"corner": np.zeros((4, 4, 3))}}), "uint8 pixels"),
            (packb({"reset": 5}), "reset: expected {'reset': {'seed': INT}}"),
            (packb({"reset": {"seed": "1"}}), "reset: expected"),
        ):
            ws.send(message)
            reply = ws.recv()
            assert isinstance(reply, str) and why in reply, reply
        ws.send(packb({"reset": {}}))
        assert unpackb(ws.recv())["reset"] == 0  # the server's --seed
        ws.send(packb(_obs()))
        assert unpackb(ws.recv())["actions"].shape == (16, 4)  # the connection still works
        ws.send(b"\x00" * (1 << 17))  # over the limit: this connection is closed ...
        with pytest.raises(ConnectionClosedError) as closed:
            ws.recv()
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
        other.send(packb(_obs()))  # ... and the other one never noticed
        assert unpackb(other.recv())["actions"].shape == (16, 4)
        other.close()


def test_a_token_turns_other_callers_away(ckpt):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from websockets.exceptions import InvalidStatus

    server = PolicyServer(TrainedPolicy(ckpt, steps=2), port=0, token="s3cret")
    with Background(server) as srv:
        for key in (None, "wrong"):
            with pytest.raises(InvalidStatus, match="401"):
                WebsocketClientPolicy(host="127.0.0.1", port=srv.port, api_key=key)
        client = WebsocketClientPolicy(host="127.0.0.1", port=srv.port, api_key="s3cret")
        assert client.infer(_obs())["actions"].shape == (16, 4)
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=10) as r:
            assert r.status == 200  # health checks need no token
    assert server.host == "127.0.0.1"  # loopback unless told otherwise
    with Background(server) as srv, pytest.raises(RuntimeError, match="did not start: .*"):
        Background(PolicyServer(TrainedPolicy(ckpt, steps=2), port=srv.port))  # port taken


def test_several_clients_at_once_each_get_their_own_session(ckpt):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    expected = TrainedPolicy(ckpt, steps=2).predict(_obs())
    got: list[np.ndarray] = []
    with Background(PolicyServer(TrainedPolicy(ckpt, steps=2), port=0)) as srv:
        clients = [WebsocketClientPolicy(host="127.0.0.1", port=srv.port) for _ in range(3)]
        threads = [
            threading.Thread(target=lambda c=c: got.append(c.infer(_obs())["actions"]))
            for c in clients
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    assert len(got) == 3
    for actions in got:
        np.testing.assert_array_equal(actions, expected)


def test_openpi_example_clients_keys_map_to_the_policy_inputs():
    spec = SimpleNamespace(state_dim=8)
    cfg = SimpleNamespace(cameras=("main", "wrist"))
    policy = SimpleNamespace(spec=spec, cfg=cfg, sim_cameras=("image", "wrist_image"))
    img = np.zeros((224, 224, 3), np.uint8)
    libero = {
        "observation/state": np.arange(8.0),
        "observation/image": img,
        "observation/wrist_image": img + 1,
        "prompt": "put the bowl on the plate",
    }
    obs = observation(libero, "libero", policy, "")
    assert obs["instruction"] == "put the bowl on the plate"
    assert set(obs["images"]) == {"image", "wrist_image"}
    assert obs["images"]["wrist_image"][0, 0, 0] == 1
    with pytest.raises(ValueError, match=r"lacks the images \['wrist_image'\]"):
        observation({k: v for k, v in libero.items() if "wrist" not in k}, "libero", policy, "")
    aloha_policy = SimpleNamespace(
        spec=SimpleNamespace(state_dim=14),
        cfg=SimpleNamespace(cameras=("main",)),
        sim_cameras=("top",),
    )
    chw = np.zeros((3, 224, 224), np.uint8)
    obs = observation(
        {"state": np.zeros(14), "images": {"cam_high": chw}}, "aloha", aloha_policy, "lift it"
    )
    assert obs["images"]["top"].shape == (224, 224, 3) and obs["instruction"] == "lift it"
    with pytest.raises(ValueError, match="observation has no 'state'"):
        observation({"images": {"cam_high": chw}}, "aloha", aloha_policy, "")
    with pytest.raises(ValueError, match="inputs must be one of"):
        PolicyServer(None, inputs="droid")  # type: ignore[arg-type]
    other = SimpleNamespace(cfg=SimpleNamespace(cameras=("main", "side")))
    with pytest.raises(ValueError, match=r"cameras \['side'\] have no key in openpi's libero"):
        PolicyServer(other, inputs="libero")  # type: ignore[arg-type]


def test_arrays_travel_in_openpi_layout():
    from openpi_client import msgpack_numpy

    a = {"x": np.arange(6, dtype=np.float32).reshape(2, 3), "n": np.int64(7), "s": "text"}
    for there, back in ((packb, msgpack_numpy.unpackb), (msgpack_numpy.packb, unpackb)):
        got = back(there(a))
        np.testing.assert_array_equal(got["x"], a["x"])
        assert got["x"].dtype == np.float32 and got["n"] == 7 and got["s"] == "text"
    with pytest.raises(ValueError, match="does not fill"):
        unpackb(packb({b"__ndarray__": True, b"data": b"123", b"dtype": "<f8", b"shape": [2]}))
    with pytest.raises(ValueError, match="refused"):
        unpackb(packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}))
    # A void scalar of a billion bytes from a 30-byte message: refused, never allocated.
    with pytest.raises(ValueError, match="scalar of dtype"):
        unpackb(packb({b"__npgeneric__": True, b"data": 10**9, b"dtype": "|V1"}))


@pytest.mark.slow
def test_a_closed_loop_through_the_server_acts_as_in_process(ckpt, tmp_path):
    from abot.sim.suites import get_suite

    suite = get_suite("metaworld")
    with Background(PolicyServer(TrainedPolicy(ckpt, steps=2, seed=1), port=0)) as srv:
        remote = RemotePolicy(srv.uri, execute=4)
        local = TrainedPolicy(ckpt, steps=2, execute=4, seed=1)
        runs = []
        for policy in (local, remote):
            from abot.sim.render import Renderer

            env = suite.make("reach-v3", 11)
            state = env.reset()
            renderer = Renderer(suite.physics(env)[0], 32)
            policy.reset("reach-v3", env.instruction, 11)
            actions = []
            for _ in range(10):
                image = renderer.render(suite.physics(env)[1], "corner")
                obs = {"state": state, "instruction": env.instruction, "images": {"corner": image}}
                a = policy.act(obs)
                actions.append(a)
                state, _ = env.step(a[0])
            renderer.close()
            runs.append(np.concatenate(actions))
        remote.close()
        np.testing.assert_array_equal(runs[0], runs[1])
        # The command path (the actions themselves are compared above): the harness through
        # the server ends the episode as the same checkpoint in-process does.
        from abot.cli import main

        common = ["--suite", "metaworld", "--tasks", "reach-v3", "--episodes", "1", "--seed", "1"]
        common += ["--execute", "4", "--workers", "1"]
        assert (
            main(["sim", "eval", "--policy", srv.uri, *common, "--out", str(tmp_path / "ws")]) == 0
        )
    assert (
        main(
            [
                "sim",
                "eval",
                "--policy",
                str(ckpt),
                "--steps",
                "2",
                *common,
                "--out",
                str(tmp_path / "local"),
            ]
        )
        == 0
    )
    rows = [json.loads((tmp_path / d / "results.jsonl").read_text()) for d in ("ws", "local")]
    keys = ("steps", "success", "seed", "reason")
    assert {k: rows[0][k] for k in keys} == {k: rows[1][k] for k in keys}
