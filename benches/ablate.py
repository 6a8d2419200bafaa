"""Ablation: AML vs v-pred vs a-pred, for chunk lengths and Euler step counts, over seeds, on
a simulated benchmark from images (camera + proprioception + instruction): MetaWorld, or the
bimanual ALOHA scenes (``--suite aloha`` with a UniACT dataset of ALOHA recordings).

For every (prediction, horizon, seed) one policy is trained; each is evaluated closed-loop with
every N. Results (resumable: finished cells are kept) go to ``OUT/results.jsonl``; the table
(mean ± std over seeds of the success rate, and validation MAE) to ``OUT/table.md`` and a plot
to ``OUT/ablation.png``.

    python benches/ablate.py --data runs/demo/data/uniact --out runs/ablate
    python benches/ablate.py --suite aloha --data runs/aloha/uniact --out runs/ablate-aloha
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np


def main() -> None:
    from abot.policy.evaluate import closed_loop, validation_mae
    from abot.policy.train import TrainConfig, train

    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", choices=["metaworld", "aloha"], default="metaworld")
    ap.add_argument("--data", required=True, help="a UniACT dataset of the suite's recordings")
    ap.add_argument("--out", default="runs/ablate")
    ap.add_argument("--predictions", nargs="*", default=["aml", "v_pred", "a_pred"])
    ap.add_argument("--horizons", nargs="*", type=int, default=[16, 30])
    ap.add_argument("--steps", nargs="*", type=int, default=[2, 4, 10])
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    ap.add_argument("--tasks", nargs="*", help="default: MetaWorld's door-open, drawer-close and "
                    "window-close (what the demo's policy solves); ALOHA's two")  # fmt: skip
    ap.add_argument("--episodes", type=int, default=3, help="per task and N")
    ap.add_argument("--size", default="tiny")
    ap.add_argument("--train-steps", type=int, default=600)  # batch 32
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if not args.tasks:
        args.tasks = (["door-open-v3", "drawer-close-v3", "window-close-v3"]
                      if args.suite == "metaworld" else ["transfer-cube", "insertion"])  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    done = {}
    if results.is_file():
        for line in results.read_text().splitlines():
            r = json.loads(line)
            done[r["prediction"], r["horizon"], r["seed"], r["steps"]] = r
    base = TrainConfig(data=args.data, size=args.size, k_draws=2, batch_size=32,
                       max_steps=args.train_steps, lr=5e-4, min_lr=2e-5, warmup=50, ema=0.99,
                       val_every=10**9, ckpt_every=args.train_steps, progress=False,
                       log_every=50)  # fmt: skip
    # Seeds outermost: a run cut short still holds every variant for the seeds it finished.
    cells = [(p, h, s) for s in args.seeds for h in args.horizons for p in args.predictions]
    for pred, h, seed in cells:
        todo = [n for n in args.steps if (pred, h, seed, n) not in done]
        if not todo:
            continue
        run = out / f"{pred}_h{h}_s{seed}"
        ckpt = train(replace(base, out=str(run), prediction=pred, horizon=h, seed=seed))
        for n in todo:
            s = closed_loop(ckpt, args.suite, tuple(args.tasks), args.episodes,
                            run / f"eval_n{n}", steps=n, seed=seed, workers=args.workers,
                            progress=False)  # fmt: skip
            mae = validation_mae(ckpt, steps=n)["overall"]
            r = {"prediction": pred, "horizon": h, "seed": seed, "steps": n,
                 "success": s["overall"]["rate"], "episodes": s["overall"]["episodes"],
                 "mae_pos": mae["mae_pos"], "mae_rot": mae["mae_rot"],
                 "mae_grip": mae["mae_grip"]}  # fmt: skip
            print(json.dumps(r), flush=True)
            with results.open("a") as f:
                f.write(json.dumps(r) + "\n")
            done[pred, h, seed, n] = r
    write_table(list(done.values()), out)


def write_table(rows: list[dict], out: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    preds = sorted({r["prediction"] for r in rows})
    hs = sorted({r["horizon"] for r in rows})
    ns = sorted({r["steps"] for r in rows})

    def cell(p: str, h: int, n: int, key: str) -> tuple[float, float, int]:
        v = [r[key] for r in rows if (r["prediction"], r["horizon"], r["steps"]) == (p, h, n)]
        return float(np.mean(v)), float(np.std(v)), len(v)

    # Rotation MAE only where the suite rotates the hand (ALOHA; MetaWorld holds it fixed).
    keys = [("success", "success"), ("mae_pos", "MAE pos (mm)")]
    if all("mae_rot" in r for r in rows) and any(r["mae_rot"] > 0 for r in rows):
        keys.append(("mae_rot", "MAE rot (mrad)"))
    lines = ["| prediction | chunk | "
             + " | ".join(f"{title} N={n}" for _, title in keys for n in ns) + " |",
             "|---|---|" + "---|" * (len(keys) * len(ns))]  # fmt: skip
    for p in preds:
        for h in hs:
            cells = [f"{m * 100:.0f} ± {s * 100:.0f} % ({k})"
                     for m, s, k in (cell(p, h, n, "success") for n in ns)]  # fmt: skip
            for key, _ in keys[1:]:
                cells += [f"{m * 1e3:.2f} ± {s * 1e3:.2f}"
                          for m, s, _ in (cell(p, h, n, key) for n in ns)]  # fmt: skip
            lines.append(f"| {p} | {h} | " + " | ".join(cells) + " |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    # Success on top; the position MAE below, which separates the variants where success does not.
    panels = [("success", "closed-loop success", 1.0), ("mae_pos", "validation MAE pos (mm)", 1e3)]
    fig, axes = plt.subplots(2, len(hs), figsize=(5 * len(hs), 6.8), squeeze=False)
    for row, (key, label, unit) in zip(axes, panels, strict=True):
        for ax, h in zip(row, hs, strict=True):
            for p in preds:
                m = [cell(p, h, n, key) for n in ns]
                ax.errorbar(ns, [x[0] * unit for x in m], yerr=[x[1] * unit for x in m],
                            marker="o", capsize=3, label=p)  # fmt: skip
            ax.set(xscale="log", xticks=ns, xticklabels=[str(n) for n in ns],
                   xlabel="Euler steps N", ylabel=label, title=f"chunk {h}")  # fmt: skip
            if key == "success":
                ax.set_ylim(0, 1)
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.legend()
    fig.tight_layout()
    fig.savefig(out / "ablation.png", dpi=110)


if __name__ == "__main__":
    main()
