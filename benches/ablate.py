"""Ablation of the action expert's recipe: prediction type (AML, v-pred, a-pred) × time schedule
(Beta(1.5, 1), logit-normal) × AML's t_eps, chunk lengths and Euler step counts, over seeds,
with the plain MLP head (``mlp``) as the floor, on a simulated benchmark from images (camera +
proprioception + instruction): MetaWorld, or the bimanual ALOHA scenes (``--suite aloha`` with a
UniACT dataset of ALOHA recordings).

For every (prediction, schedule, t_eps, chunk, seed) one policy is trained; each is evaluated
closed-loop with every N (``--episodes`` per task, the same evaluation seeds for every variant
of a seed) and by validation MAE. Each row also carries the share of training steps whose
gradient norm was clipped. Results (resumable: finished cells are kept) go to
``OUT/results.jsonl``, the table (mean ± std over seeds) to ``OUT/table.md`` and a plot to
``OUT/ablation.png``.

    python benches/ablate.py --data runs/demo/data/uniact --out runs/ablate
    python benches/ablate.py --suite aloha --data runs/aloha/uniact --out runs/ablate-aloha
    python benches/ablate.py --gpu --data runs/demo/data/uniact --out runs/ablate-gpu

``--gpu`` is the report's setting on one CUDA device in bf16: the small expert, chunks 16 and
30, N = 2, 4, 10, 10 episodes per task (30 per cell and seed over the three tasks), 1,500
training steps of 64, the closed loop in 14 CPU workers; meant to fit 10 minutes on one H100
with one seed (``--seeds 0``; an estimate from CPU timings, not yet measured on a GPU).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

PREDICTIONS = ("aml", "v_pred", "a_pred", "mlp")


def clipped_share(metrics: Path) -> float:
    """Share of the run's steps whose gradient was clipped (metrics rows are per interval)."""
    rows = [json.loads(x) for x in metrics.read_text().splitlines() if x.strip()]
    rows = [r for r in rows if "clipped_share" in r]
    steps = np.diff([0] + [r["step"] for r in rows])
    return float(np.dot(steps, [r["clipped_share"] for r in rows]) / max(1, steps.sum()))


def main() -> None:
    from abot.policy.config import DataConfig, LogConfig, OptimConfig, PolicyConfig, TrainConfig
    from abot.policy.train import train
    from abot.policy.validation import validation_mae
    from abot.sim.evaluate import closed_loop

    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", choices=["metaworld", "aloha"], default="metaworld")
    ap.add_argument("--data", required=True, help="a UniACT dataset of the suite's recordings")
    ap.add_argument("--out", default="runs/ablate")
    ap.add_argument("--predictions", nargs="*", default=list(PREDICTIONS), choices=PREDICTIONS)
    ap.add_argument(
        "--schedules", nargs="*", default=["beta", "logit_normal"], choices=["beta", "logit_normal"]
    )
    ap.add_argument(
        "--t-eps",
        nargs="*",
        type=float,
        default=[0.05],
        help="AML's clamp of 1 - tau (other predictions ignore it)",
    )
    ap.add_argument("--horizons", nargs="*", type=int, default=[16, 30])
    ap.add_argument("--steps", nargs="*", type=int, default=[2, 4, 10])
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    ap.add_argument(
        "--tasks",
        nargs="*",
        help="default: MetaWorld's door-open, drawer-close and "
        "window-close (what the demo's policy solves); ALOHA's two",
    )
    ap.add_argument("--episodes", type=int, default=10, help="per task and N")
    ap.add_argument("--size", default="tiny")
    ap.add_argument("--train-steps", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--gpu", action="store_true", help="the report's setting on one CUDA device")
    args = ap.parse_args()
    device = "auto"
    if args.gpu:
        import torch

        if not torch.cuda.is_available():
            raise SystemExit("--gpu: no CUDA device here")
        args.size, args.train_steps, args.batch_size, device = "small", 1500, 64, "cuda"
        args.workers = max(args.workers, 14)  # closed loop runs on the CPU cores beside it
    if not args.tasks:
        args.tasks = (
            ["door-open-v3", "drawer-close-v3", "window-close-v3"]
            if args.suite == "metaworld"
            else ["transfer-cube", "insertion"]
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    done = {}
    if results.is_file():
        for line in results.read_text().splitlines():
            r = json.loads(line)
            done[_key(r)] = r
    base = TrainConfig(
        device=device,
        policy=PolicyConfig(size=args.size, k_draws=2),
        data=DataConfig(path=args.data, batch_size=args.batch_size),
        optim=OptimConfig(max_steps=args.train_steps, lr=5e-4, min_lr=2e-5, warmup=50, ema=0.99),
        log=LogConfig(val_every=10**9, ckpt_every=args.train_steps, progress=False, log_every=50),
    )
    # Seeds outermost: a run cut short still holds every variant for the seeds it finished.
    # Schedule and t_eps do not apply to the MLP, t_eps only to AML.
    cells = []
    for seed in args.seeds:
        for h in args.horizons:
            for p in args.predictions:
                for sch in args.schedules if p != "mlp" else ["-"]:
                    for te in args.t_eps if p == "aml" else [0.05]:
                        cells.append((p, sch, te, h, seed))
    for pred, sch, te, h, seed in cells:
        cell = {"prediction": pred, "schedule": sch, "t_eps": te, "horizon": h, "seed": seed}
        todo = [n for n in args.steps if _key({**cell, "steps": n}) not in done]
        if not todo:
            continue
        name = pred if pred == "mlp" else f"{pred}_{sch}" + (f"_te{te:g}" if pred == "aml" else "")
        run = out / f"{name}_h{h}_s{seed}"
        head = {"prediction": "aml", "head": "mlp"} if pred == "mlp" else {"prediction": pred}
        policy = replace(
            base.policy, horizon=h, t_eps=te, schedule="beta" if sch == "-" else sch, **head
        )
        cfg = replace(base, out=str(run), seed=seed, policy=policy)
        ckpt = train(cfg)
        clip = clipped_share(run / "metrics.jsonl")
        for n in todo:
            s = closed_loop(
                ckpt,
                args.suite,
                tuple(args.tasks),
                args.episodes,
                run / f"eval_n{n}",
                steps=n,
                seed=seed,
                workers=args.workers,
                progress=False,
            )
            mae = validation_mae(ckpt, steps=n)["overall"]
            r = {
                **cell,
                "steps": n,
                "success": s["overall"]["rate"],
                "episodes": s["overall"]["episodes"],
                "mae_pos": mae["mae_pos"],
                "mae_rot": mae["mae_rot"],
                "mae_grip": mae["mae_grip"],
                "clipped_share": clip,
            }
            print(json.dumps(r), flush=True)
            with results.open("a") as f:
                f.write(json.dumps(r) + "\n")
            done[_key(r)] = r
    write_table(list(done.values()), out)


def _key(r: dict) -> tuple:
    # Rows written before schedule and t_eps were factors ran Beta times and t_eps 0.05.
    return (
        r["prediction"],
        r.get("schedule", "beta"),
        r.get("t_eps", 0.05),
        r["horizon"],
        r["seed"],
        r["steps"],
    )


def _variant(r: dict) -> str:
    p, sch, te = r["prediction"], r.get("schedule", "beta"), r.get("t_eps", 0.05)
    if p == "mlp":
        return "mlp"
    return f"{p} {sch}" + (f" t_eps={te:g}" if p == "aml" else "")


def write_table(rows: list[dict], out: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = sorted({_variant(r) for r in rows})
    hs = sorted({r["horizon"] for r in rows})
    ns = sorted({r["steps"] for r in rows})

    def cell(v: str, h: int, n: int, key: str) -> tuple[float, float, int]:
        x = [
            r[key]
            for r in rows
            if (_variant(r), r["horizon"], r["steps"]) == (v, h, n) and key in r
        ]
        if not x:
            return float("nan"), float("nan"), 0
        return float(np.mean(x)), float(np.std(x)), len(x)

    def pooled(v: str, h: int, n: int) -> str:
        """Successes over every seed's episodes, with the 95 % Wilson interval."""
        from abot.sim.evaluate import wilson

        rs = [r for r in rows if (_variant(r), r["horizon"], r["steps"]) == (v, h, n)]
        k = sum(round(r["success"] * r["episodes"]) for r in rs)
        total = sum(r["episodes"] for r in rs)
        lo, hi = wilson(k, total)
        return f"{k}/{total}, {lo * 100:.0f}–{hi * 100:.0f} %"

    # Rotation MAE only where the suite rotates the hand (ALOHA; MetaWorld holds it fixed).
    keys = [("success", "success"), ("mae_pos", "MAE pos (mm)")]
    if all("mae_rot" in r for r in rows) and any(r["mae_rot"] > 0 for r in rows):
        keys.append(("mae_rot", "MAE rot (mrad)"))
    lines = [
        "| variant | chunk | "
        + " | ".join(f"{title} N={n}" for _, title in keys for n in ns)
        + " | clipped steps |",
        "|---|---|" + "---|" * (len(keys) * len(ns) + 1),
    ]
    for v in variants:
        for h in hs:
            cells = [
                f"{m * 100:.0f} ± {s * 100:.0f} % ({k} seeds; {pooled(v, h, n)})"
                for n in ns
                for m, s, k in [cell(v, h, n, "success")]
            ]
            for key, _ in keys[1:]:
                cells += [
                    f"{m * 1e3:.2f} ± {s * 1e3:.2f}" for m, s, _ in (cell(v, h, n, key) for n in ns)
                ]
            m, s, k = cell(v, h, ns[0], "clipped_share")
            cells.append(f"{m * 100:.0f} %" if k else "-")
            lines.append(f"| {v} | {h} | " + " | ".join(cells) + " |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    # Success on top; the position MAE below, which separates the variants where success does not.
    panels = [("success", "closed-loop success", 1.0), ("mae_pos", "validation MAE pos (mm)", 1e3)]
    fig, axes = plt.subplots(2, len(hs), figsize=(5 * len(hs), 6.8), squeeze=False)
    for row, (key, label, unit) in zip(axes, panels, strict=True):
        for ax, h in zip(row, hs, strict=True):
            for v in variants:
                m = [cell(v, h, n, key) for n in ns]
                ax.errorbar(
                    ns,
                    [x[0] * unit for x in m],
                    yerr=[x[1] * unit for x in m],
                    marker="o",
                    capsize=3,
                    label=v,
                )
            ax.set(
                xscale="log",
                xticks=ns,
                xticklabels=[str(n) for n in ns],
                xlabel="Euler steps N",
                ylabel=label,
                title=f"chunk {h}",
            )
            if key == "success":
                ax.set_ylim(0, 1)
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ablation.png", dpi=110)


if __name__ == "__main__":
    main()
