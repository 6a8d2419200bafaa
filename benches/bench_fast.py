"""Peer benchmark: abot_core.fast.FastTokenizer against the reference FAST processor
re-implemented in tests/fast_reference.py (scipy DCT + the tokenizers package), in one process
on the same chunks. Prints a markdown table with ms per chunk and the speed-up.

    .venv/bin/python benches/bench_fast.py [--n 2000] [--fit-n 5000] [--repeat 3]

Times are the best of ``--repeat`` runs over a batch of ``--n`` chunks. "1 thread" rows run
abot_core with parallelism off. The reference encodes one chunk per tokenizer call, as the
reference processor does; its ``encode_batch`` column (parallel Rust inside tokenizers) is the
strongest form of the peer, shown too. Its BPE training is parallel inside tokenizers.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path

# Neither side calls BLAS (scipy.fft is pocketfft), but idle OpenBLAS workers that numpy starts
# spin after any BLAS call and take a core from the tokenizer's threads on a 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from fast_reference import ReferenceFast, synthetic_chunks  # noqa: E402
from timing import best  # noqa: E402

import abot_core  # noqa: E402
from abot_core.fast import FastTokenizer  # noqa: E402


def row(
    name: str, ours: float, ours1: float, ref: float, per: int, batched: float | None = None
) -> str:
    ms = 1e3 / per
    line = (
        f"| {name} | {ours * ms:.4f} | {ours1 * ms:.4f} | {ref * ms:.4f} "
        f"| {ref / ours:.1f}× | {ref / ours1:.1f}× |"
    )
    if batched is None:
        return line + " — | — |"
    return line + f" {batched * ms:.4f} | {batched / ours:.1f}× |"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--fit-n", type=int, default=5000)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()

    lines = [
        "| operation | ours (ms/chunk) | ours, 1 thread | reference (ms/chunk) | speed-up "
        "| 1 thread | reference, encode_batch | speed-up |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t, d in [(50, 14), (16, 14)]:
        chunks = synthetic_chunks(args.n, t, d, seed=1)
        ours, ref = FastTokenizer.fit(chunks), ReferenceFast.fit(chunks)
        ids = ours.encode(chunks)
        assert ids == ref.encode(chunks) == ref.encode_per_chunk(chunks)

        def timed(fn: Callable[[], object]) -> tuple[float, float]:
            fast = best(fn, args.repeat)
            abot_core.set_parallelism(False)
            try:
                return fast, best(fn, args.repeat)
            finally:
                abot_core.set_parallelism(True)

        enc, enc1 = timed(lambda c=chunks, o=ours: o.encode(c))
        ref_enc = best(lambda c=chunks, r=ref: r.encode_per_chunk(c), args.repeat)
        ref_batch = best(lambda c=chunks, r=ref: r.encode(c), args.repeat)
        lines.append(row(f"encode {t}×{d}", enc, enc1, ref_enc, args.n, ref_batch))
        dec, dec1 = timed(lambda i=ids, o=ours, t=t, d=d: o.decode(i, t, d))
        ref_dec = best(lambda i=ids, r=ref, t=t, d=d: r.decode(i, t, d), args.repeat)
        lines.append(row(f"decode {t}×{d}", dec, dec1, ref_dec, args.n))

    fit_chunks = synthetic_chunks(args.fit_n, 50, 14, seed=2)
    fit_repeat = max(1, args.repeat - 1)
    fit = best(lambda: FastTokenizer.fit(fit_chunks), fit_repeat)
    abot_core.set_parallelism(False)
    try:
        fit1 = best(lambda: FastTokenizer.fit(fit_chunks), fit_repeat)
    finally:
        abot_core.set_parallelism(True)
    ref_fit = best(lambda: ReferenceFast.fit(fit_chunks), fit_repeat)
    lines.append(
        f"| fit {args.fit_n} × (50×14) (s total) | {fit:.2f} s | {fit1:.2f} s | {ref_fit:.2f} s "
        f"| {ref_fit / fit:.1f}× | {ref_fit / fit1:.1f}× | — | — |"
    )

    print(
        f"FAST tokenizer, batch of {args.n} chunks, best of {args.repeat}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS', 'unset')}, "
        f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}\n"
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
