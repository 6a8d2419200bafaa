"""``abot serve``: a trained policy behind a websocket, wire-compatible with openpi's client.

The protocol is openpi's (its ``WebsocketClientPolicy`` works unchanged): on connect the server
sends one msgpack message of metadata; then each binary message from the client is an
observation dict and each reply a dict with ``actions`` — the native actions (H, action_dim) of
the embodiment chosen at start-up, through ``from_unified`` at the observation's state — and
``server_timing`` (``infer_ms``, and ``prev_total_ms`` of the previous round trip). numpy arrays
travel as msgpack maps ``{__ndarray__, data, dtype, shape}`` (:func:`packb` / :func:`unpackb`).
A request that cannot be served gets a text frame with the reason (openpi's client raises it)
and the connection stays open; a message over the size limit closes that connection with code
1009; other clients never notice either. ``GET /healthz`` answers ``OK``.

Observation keys (``--inputs``):

- ``abot``: ``state`` (state_dim,), ``instruction`` (or ``prompt``), ``images`` — a dict keyed
  by the source's camera names (metadata ``image_keys``), HWC or CHW uint8.
- ``libero``: openpi's LIBERO example client — ``observation/state`` (8,),
  ``observation/image`` (the ``main`` camera), ``observation/wrist_image`` (``wrist``),
  ``prompt``.
- ``aloha``: openpi's ALOHA example client — ``state`` (14,), ``images`` with ``cam_high``
  (``main``), ``cam_left_wrist`` / ``cam_right_wrist`` (``left_wrist`` / ``right_wrist``), CHW;
  it sends no ``prompt``, so ``--prompt`` gives the instruction.

Each connection starts an episode of its own (sampling noise and rotation-vector continuity); a
message ``{"reset": {"seed": S}}`` starts a new one, as :meth:`TrainedPolicy.reset` does, and
replies ``{"reset": S}``. openpi's clients never send it (their ``reset()`` is local), so over
one of their connections the noise stream and the rotation continuity run on from episode to
episode; the seed of a fresh connection is ``abot serve --seed``. Replies also carry
``unified_actions`` (H, 14), which :class:`RemotePolicy` converts row by row at the live state,
exactly as the in-process policy.
"""

from __future__ import annotations

import asyncio
import copy
import hmac
import http
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from abot.policy.inference import TrainedPolicy

# Dataset camera names per client key, for openpi's example clients.
INPUTS: dict[str, dict[str, Any]] = {
    "abot": {},
    "libero": {
        "state": "observation/state",
        "instruction": "prompt",
        "images": {"observation/image": "main", "observation/wrist_image": "wrist"},
    },
    "aloha": {
        "state": "state",
        "instruction": "prompt",
        "images": {
            "cam_high": "main",
            "cam_left_wrist": "left_wrist",
            "cam_right_wrist": "right_wrist",
        },
        "nested": "images",
    },
}
_ARRAY, _SCALAR = b"__ndarray__", b"__npgeneric__"
_KINDS = "biuf"  # bool, integers, floats: never objects, voids or complex


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in _KINDS:
        raise ValueError(f"cannot send an array of dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {_ARRAY: True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": a.shape}
    if isinstance(obj, np.generic):
        return {_SCALAR: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict[Any, Any]) -> Any:
    if _ARRAY in obj:
        dtype = np.dtype(obj[b"dtype"])
        shape = tuple(int(n) for n in obj[b"shape"])
        if dtype.kind not in _KINDS or min(shape, default=1) < 0:
            raise ValueError(f"array of dtype {dtype} and shape {shape} refused")
        if int(np.prod(shape)) * dtype.itemsize != len(obj[b"data"]):
            raise ValueError(f"array data of {len(obj[b'data'])} bytes does not fill {shape}")
        return np.frombuffer(obj[b"data"], dtype=dtype).reshape(shape)
    if _SCALAR in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind not in _KINDS or type(obj[b"data"]) not in (bool, int, float):
            raise ValueError(f"scalar of dtype {dtype} refused")
        return dtype.type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """``obj`` as msgpack, numpy arrays in openpi's layout."""
    import msgpack  # type: ignore[import-untyped]

    out: bytes = msgpack.packb(obj, default=_encode)
    return out


def unpackb(data: bytes) -> Any:
    """The inverse of :func:`packb`; arrays come back read-only."""
    import msgpack

    return msgpack.unpackb(data, object_hook=_decode)


def metadata(policy: TrainedPolicy, dataset: str, inputs: str) -> dict[str, Any]:
    """What a client learns on connect."""
    import abot

    spec = policy.spec
    return {
        "server": "abot",
        "version": abot.__version__,
        "dataset": dataset,
        "embodiment": policy.embodiment,
        "action_dim": spec.action_dim,
        "state_dim": spec.state_dim,
        "horizon": policy.cfg.horizon,
        "steps": policy.steps,
        "cameras": list(policy.cfg.cameras),
        "image_keys": list(policy.sim_cameras),
        "image_size": policy.cfg.image_size,
        "inputs": inputs,
        "spec": spec.to_dict(),
    }


def _image(name: str, value: Any) -> np.ndarray:
    img = np.asarray(value)
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = img.transpose(1, 2, 0)  # CHW, as openpi's ALOHA client sends
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"{name}: an (H, W, 3) or (3, H, W) image, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"{name}: uint8 pixels, got {img.dtype}")
    return img


def observation(obs: Any, inputs: str, policy: TrainedPolicy, prompt: str) -> dict[str, Any]:
    """A client's observation as :meth:`TrainedPolicy.predict` takes it; ValueError names the
    first missing or malformed key."""
    if not isinstance(obs, dict):
        raise ValueError(f"observation: a map of keys to values, got {type(obs).__name__}")
    if inputs == "abot":
        state_key, text_key = "state", "instruction" if "instruction" in obs else "prompt"
        images = obs.get("images", {})
        if not isinstance(images, dict):
            raise ValueError("images: a map of camera names to images")
        by_key = {k: _image(f"images[{k!r}]", v) for k, v in images.items()}
    else:
        m = INPUTS[inputs]
        state_key, text_key = m["state"], m["instruction"]
        source = obs.get(m["nested"], {}) if "nested" in m else obs
        to_key = dict(zip(policy.cfg.cameras, policy.sim_cameras, strict=True))
        by_key = {
            to_key[cam]: _image(key, source[key])
            for key, cam in m["images"].items()
            if key in source and cam in to_key
        }
    if state_key not in obs:
        raise ValueError(f"observation has no {state_key!r} (keys: {sorted(map(str, obs))})")
    state = np.asarray(obs[state_key], dtype=np.float64)
    if state.shape != (policy.spec.state_dim,) or not np.isfinite(state).all():
        raise ValueError(
            f"{state_key}: {policy.spec.state_dim} finite values expected, got shape {state.shape}"
        )
    missing = [k for k in policy.sim_cameras if k not in by_key]
    if missing:
        raise ValueError(f"observation lacks the images {missing} (inputs {inputs!r})")
    text = obs.get(text_key, prompt)
    return {"state": state, "instruction": str(text or prompt), "images": by_key}


@dataclass
class _Session:
    policy: TrainedPolicy
    prev_total_ms: float | None = None


class PolicyServer:
    """Serves ``policy`` (a :class:`TrainedPolicy`) to any number of clients at once."""

    def __init__(
        self,
        policy: TrainedPolicy,
        host: str = "127.0.0.1",
        port: int = 8000,
        inputs: str = "abot",
        token: str | None = None,
        prompt: str = "",
        max_bytes: int = 16 << 20,
    ) -> None:
        if inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {sorted(INPUTS)}, got {inputs!r}")
        self.policy, self.host, self.port = policy, host, port
        self.inputs, self.token, self.prompt, self.max_bytes = inputs, token, prompt, max_bytes
        if inputs != "abot":
            mapped = set(INPUTS[inputs]["images"].values())
            unmapped = [c for c in policy.cfg.cameras if c not in mapped]
            if unmapped:
                raise ValueError(
                    f"inputs {inputs!r}: the policy's cameras {unmapped} have no key in openpi's "
                    f"{inputs} client (it sends {sorted(mapped)}); use --inputs abot"
                )
        self.meta = metadata(policy, policy.dataset, inputs)
        # One inference at a time: the weights (and a VLM's tokenizer) are shared, and each
        # call already uses every torch thread.
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="abot-infer")

    def _request(self, connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.token:
            # As bytes: header text may hold undecodable bytes (surrogate escapes).
            given = request.headers.get("Authorization", "").encode("utf-8", "surrogateescape")
            if not hmac.compare_digest(given, f"Api-Key {self.token}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "a valid Api-Key\n")
        return None

    def _infer(self, session: _Session, message: Any) -> dict[str, Any]:
        policy = session.policy
        if isinstance(message, dict) and set(message) == {"reset"}:
            r = message["reset"]
            seed = r.get("seed", policy.seed) if isinstance(r, dict) else None
            if type(seed) is not int:
                raise ValueError(f"reset: expected {{'reset': {{'seed': INT}}}}, got {message!r}")
            policy.reset("", "", seed)
            return {"reset": seed}
        obs = observation(message, self.inputs, policy, self.prompt)
        u = policy.predict_unified(obs)
        from abot_core import codec

        states = np.repeat(obs["state"][None], len(u), axis=0)
        actions = np.asarray(codec.from_unified(u, states, policy.spec), dtype=np.float64)
        return {"actions": actions, "unified_actions": u}

    async def _handle(self, ws: Any) -> None:
        import websockets

        # A session shares the weights and owns its episode state.
        session = _Session(copy.copy(self.policy))
        session.policy.reset("", "", self.policy.seed)
        loop = asyncio.get_running_loop()
        try:
            await ws.send(packb(self.meta))
        except websockets.ConnectionClosed:
            return
        while True:
            try:
                data = await ws.recv()
            except websockets.ConnectionClosed:
                return
            start = time.monotonic()
            try:
                if isinstance(data, str):
                    raise ValueError("send observations as binary msgpack frames")
                try:
                    message = unpackb(data)
                except Exception as e:
                    raise ValueError(f"not a msgpack message: {e}") from None
                t = time.monotonic()
                reply = await loop.run_in_executor(self._pool, self._infer, session, message)
                reply["server_timing"] = {"infer_ms": (time.monotonic() - t) * 1000}
                if session.prev_total_ms is not None:
                    reply["server_timing"]["prev_total_ms"] = session.prev_total_ms
                await ws.send(packb(reply))
            except websockets.ConnectionClosed:
                return
            except Exception as e:  # the reply says why; the connection stays usable
                try:
                    await ws.send(f"{type(e).__name__}: {e}")
                except websockets.ConnectionClosed:
                    return
            session.prev_total_ms = (time.monotonic() - start) * 1000

    async def run(self, started: Callable[[int], None] | None = None) -> None:
        """Serves until cancelled; ``started`` gets the bound port (useful with port 0)."""
        from websockets.asyncio.server import serve

        async with serve(
            self._handle,
            self.host,
            self.port,
            compression=None,
            max_size=self.max_bytes,
            process_request=self._request,
        ) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            if started is not None:
                started(port)
            await server.serve_forever()

    def serve_forever(self) -> None:
        asyncio.run(self.run(lambda p: print(f"serving on ws://{self.host}:{p}", flush=True)))


class Background:
    """A :class:`PolicyServer` on a thread of this process (tests and benchmarks)."""

    def __init__(self, server: PolicyServer) -> None:
        self._loop = asyncio.new_event_loop()
        ready = threading.Event()
        self.port = 0

        def started(port: int) -> None:
            self.port = port
            ready.set()

        self._task: asyncio.Task[None] | None = None
        failed: list[BaseException] = []

        def main() -> None:
            asyncio.set_event_loop(self._loop)
            self._task = self._loop.create_task(server.run(started))
            try:
                self._loop.run_until_complete(self._task)
            except asyncio.CancelledError:
                pass
            except BaseException as e:  # e.g. the port is taken: say so to the caller
                failed.append(e)
                ready.set()
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=main, daemon=True)
        self._thread.start()
        if not ready.wait(30):
            raise RuntimeError("the policy server did not start within 30 s")
        if failed:
            raise RuntimeError(f"the policy server did not start: {failed[0]}") from failed[0]
        self.uri = f"ws://{server.host}:{self.port}"

    def close(self) -> None:
        if self._task is not None:
            self._loop.call_soon_threadsafe(self._task.cancel)
        self._thread.join(10)

    def __enter__(self) -> Background:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RemotePolicy:
    """A policy served by ``abot serve`` (abot inputs), as the simulation harness drives it:
    one chunk per ``execute`` steps, each row converted at the live state as in-process."""

    def __init__(
        self, uri: str, token: str | None = None, execute: int = 8, timeout: float = 300.0
    ) -> None:
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {token}"} if token else None
        self._ws = connect(uri, compression=None, max_size=None, additional_headers=headers)
        self.timeout = timeout
        first = self._ws.recv(timeout)
        if isinstance(first, str):
            raise RuntimeError(f"policy server: {first}")
        self.metadata: dict[str, Any] = unpackb(first)
        from abot_core import codec

        self.spec = codec.ActionSpec.from_dict(self.metadata["spec"])
        self.execute = execute
        self._chunk: np.ndarray | None = None
        self._used = 0

    def _call(self, message: dict[str, Any]) -> dict[str, Any]:
        self._ws.send(packb(message))
        reply = self._ws.recv(self.timeout)
        if isinstance(reply, str):
            raise RuntimeError(f"policy server: {reply}")
        out: dict[str, Any] = unpackb(reply)
        return out

    def reset(self, task: str, instruction: str, seed: int) -> None:
        self._call({"reset": {"seed": seed}})
        self._chunk, self._used = None, 0

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        from abot_core import codec

        if self._chunk is None or self._used >= min(self.execute, len(self._chunk)):
            obs = {k: v for k, v in observation.items() if k in ("state", "instruction", "images")}
            self._chunk, self._used = np.asarray(self._call(obs)["unified_actions"]), 0
        row = self._chunk[self._used : self._used + 1]
        self._used += 1
        state = np.asarray(observation["state"], np.float64)[None]
        return np.asarray(codec.from_unified(row, state, self.spec))

    def close(self) -> None:
        self._ws.close()
