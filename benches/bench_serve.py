"""Policy server latency at batch 1: a round trip through ``abot serve`` (openpi's own
``WebsocketClientPolicy``, loopback) against the same checkpoint's in-process ``predict``, in
one run, interleaved.

    .venv/bin/python benches/bench_serve.py --run runs/demo/train [--calls N] [--steps N]

Each call is one observation of the checkpoint's shape (its cameras at 64x64, random pixels)
and one chunk back. The server runs in this process on its own thread, so the difference is
the protocol: msgpack, the websocket and the event loop's hand-off to the inference thread.
"""

from __future__ import annotations

import argparse
import platform
import time
from datetime import UTC, datetime

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", required=True, help="a checkpoint or a training run folder")
    parser.add_argument("--calls", type=int, default=100)
    parser.add_argument("--steps", type=int, default=None, help="Euler steps (default: trained)")
    args = parser.parse_args()
    import torch
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from abot.policy.inference import TrainedPolicy
    from abot.serve import Background, PolicyServer

    local = TrainedPolicy(args.run, steps=args.steps)
    rng = np.random.default_rng(0)
    obs = {
        "state": np.zeros(local.spec.state_dim),
        "instruction": "open the door",
        "images": {k: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for k in local.sim_cameras},
    }
    times: dict[str, list[float]] = {"in-process predict": [], "abot serve round trip": []}
    server_ms: list[float] = []
    with Background(PolicyServer(TrainedPolicy(args.run, steps=args.steps), port=0)) as srv:
        client = WebsocketClientPolicy(host="127.0.0.1", port=srv.port)
        for _ in range(5):  # warm-up
            local.predict(obs)
            client.infer(obs)
        for _ in range(args.calls):
            t = time.perf_counter()
            local.predict(obs)
            times["in-process predict"].append(time.perf_counter() - t)
            t = time.perf_counter()
            reply = client.infer(obs)
            times["abot serve round trip"].append(time.perf_counter() - t)
            server_ms.append(reply["server_timing"]["infer_ms"])
    print(
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, torch "
        f"{torch.__version__}, {torch.get_num_threads()} threads; policy {local.cfg.size}, "
        f"N = {local.steps}, cameras {list(local.sim_cameras)}, {args.calls} calls each"
    )
    print("| path | median (ms) | p90 (ms) |\n|---|---|---|")
    for name, ts in times.items():
        ms = np.array(ts) * 1000
        print(f"| {name} | {np.median(ms):.2f} | {np.percentile(ms, 90):.2f} |")
    med, p90 = np.median(server_ms), np.percentile(server_ms, 90)
    print(f"| (of which the server's infer_ms) | {med:.2f} | {p90:.2f} |")


if __name__ == "__main__":
    main()
