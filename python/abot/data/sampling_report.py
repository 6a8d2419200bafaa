"""``abot sampling-report``: the ABot-M0 report's sampling diagnostics for a UniACT mix, as PNG
files — embodiment share per strategy, skill rank–probability, Lorenz curves with Gini
coefficients, and Coverage@T (expected distinct skills after T draws).

A skill is an instruction (task). All figures come from the exact per-frame probabilities of
each strategy, not from a simulation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from abot.data.sampling import FrameIndex, coverage, frame_probabilities, gini, group_shares, lorenz

STRATEGIES = ("trajectory", "task", "embodiment", "multilevel")


def write_report(
    index: FrameIndex,
    embodiment_names: list[str],
    out: Path,
    single_arm_share: float = 0.5,
    budget: int = 10_000,
) -> dict[str, Path]:
    """Draws the four figures into ``out``; returns name → PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    probs = {
        s: frame_probabilities(index, s, single_arm_share=single_arm_share) for s in STRATEGIES
    }
    skill = {s: np.array(list(group_shares(p, index.task).values())) for s, p in probs.items()}
    files = {}

    fig, ax = plt.subplots(figsize=(7, 4))
    bottom = np.zeros(len(STRATEGIES))
    for e, name in enumerate(embodiment_names):
        share = np.array([group_shares(probs[s], index.embodiment).get(e, 0.0) for s in STRATEGIES])
        ax.bar(STRATEGIES, share, bottom=bottom, label=name)
        bottom += share
    ax.set_ylabel("share of draws")
    ax.set_title("Embodiment share per sampling strategy")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1, 1))
    files["embodiment_share"] = _save(fig, out / "embodiment_share.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    for s in STRATEGIES:
        v = np.sort(skill[s])[::-1]
        ax.plot(np.arange(1, len(v) + 1), v, marker="o", ms=3, label=s)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("skill rank")
    ax.set_ylabel("sampling probability")
    ax.set_title("Skill rank-probability")
    ax.legend()
    files["skill_rank"] = _save(fig, out / "skill_rank.png")

    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="equality")
    for s in STRATEGIES:
        x, y = lorenz(skill[s])
        ax.plot(x, y, label=f"{s} (Gini {gini(skill[s]):.3f})")
    ax.set_xlabel("share of skills (least sampled first)")
    ax.set_ylabel("share of draws")
    ax.set_title("Lorenz curves of skill sampling")
    ax.legend(fontsize=8)
    files["lorenz"] = _save(fig, out / "lorenz.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    t = np.unique(np.geomspace(1, budget, 200).astype(np.int64))
    for s in STRATEGIES:
        ax.plot(t, coverage(skill[s], t), label=s)
    ax.axhline(len(skill["task"]), color="k", lw=0.8, ls=":", label="all skills")
    ax.set_xscale("log")
    ax.set_xlabel("draws T")
    ax.set_ylabel("expected distinct skills")
    ax.set_title("Coverage@T")
    ax.legend()
    files["coverage"] = _save(fig, out / "coverage.png")
    return files


def _save(fig: object, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()  # type: ignore[attr-defined]
    fig.savefig(path, dpi=110)  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]
    return path
