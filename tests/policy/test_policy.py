"""Feature providers, the FAST head, training (resume, DDP), inference and closed loop."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from abot.data.split import KINDS
from abot.policy.checkpoint import latest_checkpoint
from abot.policy.config import (
    SPLITS,
    DataConfig,
    LogConfig,
    OptimConfig,
    PolicyConfig,
    TrainConfig,
    override,
    settings,
)
from abot.policy.features import EmbeddedFeatures, Fused3D, random_shift, vocabulary
from abot.policy.model import read_policy_file
from abot.policy.train import lr_at, train

ROOT = Path(__file__).resolve().parents[2]


def _batch(b=3, size=32, cams=("main",)):
    g = torch.Generator().manual_seed(0)
    batch = {
        "instruction": ["reach the goal", "press the button", "open a zebra"][:b],
        "observation.state": torch.randn(b, 14, generator=g),
        "camera_mask": torch.ones(b, len(cams), dtype=torch.bool),
    }
    for c in cams:
        batch["observation.images." + c] = torch.randint(
            0, 255, (b, 3, size, size), generator=g, dtype=torch.uint8
        )
    return batch


def test_embedded_features_tokens_and_masks():
    voc = vocabulary(["Reach the goal!", "press the button"])
    assert voc == ["button", "goal", "press", "reach", "the"]
    f = EmbeddedFeatures(["main", "wrist"], voc, dim=32, state_token=True).eval()
    batch = _batch(cams=("main", "wrist"))
    batch["camera_mask"][1, 1] = False
    tokens, mask = f(batch)
    assert tokens.shape == (3, 16 + 2 * 64 + 1, 32) and mask.shape == (3, 16 + 2 * 64 + 1)
    ids, word_mask = f.token_ids(batch["instruction"])
    assert ids[0, :3].tolist() == [5, 6, 3] and word_mask[0].sum() == 3
    assert ids[2, :3].tolist() == [1, 1, 1]  # unknown words share one id
    assert not mask[1, 16 + 64 : 16 + 128].any() and mask[1, 16:80].all()
    assert mask[:, -1].all()


def test_random_shift_is_a_bounded_translation():
    x = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).reshape(2, 3, 8, 8)
    assert torch.equal(random_shift(x, 0, None), x)
    g = torch.Generator().manual_seed(1)
    y = random_shift(x, 2, g)
    assert y.shape == x.shape
    padded = torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate")
    for i in range(2):  # each output is one 8×8 window of the padded image
        hits = [
            (dy, dx)
            for dy in range(5)
            for dx in range(5)
            if torch.equal(padded[i, :, dy : dy + 8, dx : dx + 8], y[i])
        ]
        assert hits


@pytest.mark.parametrize("mode", ["cross_attn", "concat", "qformer"])
def test_3d_fusion_modes_with_a_stand_in_encoder(mode):
    base = EmbeddedFeatures(["main"], ["reach"], dim=32).eval()

    class StandIn(torch.nn.Module):  # a VGGT-like contract: images -> (B, L3, dim3)
        def __init__(self):
            super().__init__()
            self.proj = torch.nn.Linear(3, 24)

        def forward(self, batch):
            x = batch["observation.images.main"].float().flatten(2).transpose(1, 2)[:, :10]
            return self.proj(x / 255)

    fused = Fused3D(base, StandIn(), dim3=24, mode=mode, queries=5).eval()
    batch = _batch()
    t0, m0 = base(batch)
    t, m = fused(batch)
    extra = {"cross_attn": 0, "concat": 10, "qformer": 5}[mode]
    assert t.shape == (3, t0.shape[1] + extra, 32) and m.shape == t.shape[:2]
    if mode == "cross_attn":
        assert torch.equal(t, t0)  # zero-initialised gate: a fresh fusion changes nothing
        with torch.no_grad():
            fused.gate.fill_(1.0)
        assert not torch.allclose(fused(batch)[0], t0)
    (fused(batch)[0].sum()).backward()
    assert (
        fused.encoder.proj.weight.grad is not None
        and fused.encoder.proj.weight.grad.abs().sum() > 0
    )


@pytest.mark.parametrize("fusion", ["cross_attn", "qformer"])
def test_a_pluggable_3d_encoder_trains_with_the_policy(fusion):
    from abot.policy.config import PolicyConfig
    from abot.policy.model import AMLPolicy

    cfg = PolicyConfig(
        size="tiny",
        cameras=("main",),
        vocabulary=("reach",),
        encoder3d="standin3d:build",
        fusion=fusion,
    )
    policy = AMLPolicy(cfg)
    assert isinstance(policy.features, Fused3D)
    batch = _batch()
    batch["action"] = torch.randn(3, 16, 14)
    batch["action_mask"] = torch.ones(3, 16, 14, dtype=torch.bool)
    opt = torch.optim.SGD(policy.parameters(), lr=0.1)
    # Zero-initialised output, AdaLN gates and fusion gate open one after another.
    for _ in range(5):
        opt.zero_grad()
        policy(batch)["loss"].backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)  # as the trainer does
        opt.step()
    assert policy.features.encoder.proj.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="cannot import"):
        AMLPolicy(PolicyConfig(size="tiny", encoder3d="nowhere:build"))


def test_vlm_adapter_on_a_tiny_qwen3_vl(tmp_path):
    pytest.importorskip("transformers")
    from vlm_fixture import tiny_qwen3_vl

    from abot.policy.vlm import VLM_KEYS, VLMFeatures

    folder = tiny_qwen3_vl(tmp_path / "qwen")
    batch = _batch(b=2, size=64)
    last = VLMFeatures.from_pretrained(folder, cameras=("main",)).eval()

    tokens, mask = last(batch)
    # Independent path: the model's own forward from the processor's token ids.
    prepared = last.inputs(batch)
    enc = {k.removeprefix("vlm."): prepared[k] for k in VLM_KEYS}
    with torch.no_grad():
        ref = last.vlm(**enc, output_hidden_states=True).hidden_states
    m = enc["attention_mask"].bool()
    assert torch.equal(mask, m)
    assert torch.allclose(tokens[m], ref[-1][m], atol=1e-5)
    mid = VLMFeatures(last.vlm, last.processor, ("main",), layer="intermediate").eval()
    assert torch.allclose(mid(batch)[0][m], ref[1][m], atol=1e-5)  # round(0.7 * 2) = 1
    everything = VLMFeatures(last.vlm, last.processor, ("main",), layer="all").eval()
    assert everything.dim == 128
    assert torch.allclose(everything(batch)[0][m], torch.cat(ref[1:], -1)[m], atol=1e-5)
    q = VLMFeatures(last.vlm, last.processor, ("main",), action_queries=64).eval()
    qt, qm = q(batch)
    assert qt.shape == (2, 64, 64) and qm.all()
    other = dict(batch, **{"observation.images.main": 255 - batch["observation.images.main"]})
    assert not torch.allclose(last(other)[0], tokens)  # the image reaches the features
    with pytest.raises(FileNotFoundError, match="Qwen3-VL checkpoint"):
        VLMFeatures.from_pretrained(tmp_path / "missing")


def test_vlm_features_drive_the_action_expert(tmp_path):
    pytest.importorskip("transformers")
    from vlm_fixture import tiny_qwen3_vl

    from abot.policy.config import PolicyConfig
    from abot.policy.model import AMLPolicy

    folder = tiny_qwen3_vl(tmp_path / "qwen")
    cfg = PolicyConfig(size="tiny", features=f"vlm:{folder}", cameras=("main",), action_queries=8)
    policy = AMLPolicy(cfg)
    batch = _batch(b=2, size=64)
    batch["action"] = torch.randn(2, 16, 14)
    batch["action_mask"] = torch.ones(2, 16, 14, dtype=torch.bool)
    opt = torch.optim.SGD(policy.parameters(), lr=0.1)
    for _ in range(3):  # the zero-initialised output layers pass no gradient on the first step
        opt.zero_grad()
        loss = policy(batch)["loss"]
        loss.backward()
        opt.step()
    assert torch.isfinite(loss)
    grads = [p.grad for p in policy.features.vlm.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)  # trained end to end
    assert policy.sample(batch, steps=2).shape == (2, 16, 14)


def test_fast_head_learns_token_sequences_and_counts_failures():
    from abot.policy.fast_head import FastHead, decode_tokens
    from abot_core.fast import FastTokenizer

    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 16)[:, None]
    chunks = np.sin(2 * np.pi * (t + rng.random((40, 1, 14)))) * 0.5
    tok = FastTokenizer.fit(chunks, scale=10, vocab_size=300)
    seqs = tok.encode(chunks[:4])
    torch.manual_seed(0)
    head = FastHead(cond_dim=8, vocab=tok.bpe_vocab_size, max_len=2 * max(map(len, seqs)), width=64)
    cond = torch.eye(8)[:4, None, :].repeat(1, 2, 1)  # one distinct condition per sequence
    cmask = torch.ones(4, 2, dtype=torch.bool)
    targets = head.targets(seqs)
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    for _ in range(300):
        loss = head.loss(targets, cond, cmask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.eval()
    out = head.generate(cond, cmask)
    assert out == seqs
    actions, valid = decode_tokens(tok, out, 16, 14)
    assert valid.all()
    np.testing.assert_allclose(actions, tok.decode(seqs, 16, 14), atol=0)
    _, valid = decode_tokens(tok, [[tok.bpe_vocab_size + 5], seqs[0][:-3]], 16, 14)
    assert not valid.any()  # garbage is flagged, never silently a zero action


def test_schedule_and_overrides():
    cfg = OptimConfig(lr=1e-3, min_lr=1e-4, warmup=10, max_steps=110)
    assert lr_at(cfg, 0) == pytest.approx(1e-4) and lr_at(cfg, 9) == pytest.approx(1e-3)
    assert lr_at(cfg, 60) == pytest.approx(5.5e-4) and lr_at(cfg, 110) == pytest.approx(1e-4)
    c = override(
        TrainConfig(),
        [
            "policy.size=tiny",
            "optim.lr=5e-1",
            "data.cameras=[main,wrist]",
            "policy.state_token=true",
        ],
    )
    assert (c.policy.size, c.optim.lr, c.data.cameras) == ("tiny", 0.5, ("main", "wrist"))
    assert c.policy.state_token is True
    assert override(c, ["data.cameras=null", "out=2024"]).data.cameras is None
    assert override(c, ["out=2024"]).out == "2024"  # text stays text
    for pair, why in (
        ("nope=1", "no setting nope; known: out, seed"),
        ("lr=1e-4", "no setting lr; did you mean optim.lr? known:"),
        ("optim.lr=.nan", "optim.lr = nan is not a finite number"),
        ("optim.clip=.inf", "optim.clip = inf is not a finite number"),
        ("data.image_size=-1", "data.image_size must be >= 0"),
        ("policy.nope=1", "no setting policy.nope"),
        ("policy=tiny", "no setting policy;"),
        ("x.lr=1", "x is not a section"),
        ("optim.lr", "expected KEY=VALUE"),
        ("optim.lr=fast", "optim.lr = 'fast' is not a finite number"),
        ("optim.max_steps=3.5", "optim.max_steps = 3.5 is not an integer"),
        ("seed=true", "seed = True is not an integer"),  # not 1
        ("data.cameras=main,wrist", "is not a list of text or null"),  # not ('m', 'a', ...)
        ("data.cameras=None", "is not a list of text or null"),  # not ('N', 'o', 'n', 'e')
        ("policy.cameras=[main]", "policy.cameras is read from data.cameras"),
        ("data.val_split=half", "val_split must be KIND:N"),
        ("policy.t_eps=0", "t_eps must be in (0, 1)"),
    ):
        with pytest.raises(ValueError, match=re.escape(why)):
            override(TrainConfig(), [pair])
    assert SPLITS == KINDS


def _cfg(data, out, *pairs):
    base = TrainConfig(
        out=str(out),
        policy=PolicyConfig(size="tiny", k_draws=2),
        data=DataConfig(path=str(data), batch_size=8),
        optim=OptimConfig(max_steps=6, warmup=2, ema=0.9),
        log=LogConfig(log_every=1, val_every=3, val_frames=16, ckpt_every=3, progress=False),
    )
    return override(base, list(pairs))


def _weights(ckpt, name="model"):
    from safetensors.torch import load_file

    return load_file(str(Path(ckpt) / f"{name}.safetensors"))


def test_the_ema_follows_the_live_weights(mw_uniact, tmp_path):
    # With a decay near 0 the average is the last step's weights; an average that had lost
    # track of them would still hold the initial ones.
    ckpt = train(_cfg(mw_uniact, tmp_path / "ema", "optim.max_steps=3", "optim.ema=1e-6"))
    live, ema = _weights(ckpt), _weights(ckpt, "ema")
    moved = [k for k in live if not torch.equal(live[k], ema[k])]
    assert all(torch.allclose(live[k], ema[k], atol=1e-5) for k in live)
    assert moved  # lerp by 1 - 1e-6 is not an exact copy


@pytest.mark.parametrize("workers", [0, 1])
def test_resumed_training_ends_with_the_same_weights(mw_uniact, tmp_path, workers):
    full = train(_cfg(mw_uniact, tmp_path / "full", f"data.workers={workers}"))
    # Stop after the step-3 checkpoint, then resume to step 6.
    train(_cfg(mw_uniact, tmp_path / "cut", f"data.workers={workers}", "optim.max_steps=3"))
    resumed = train(_cfg(mw_uniact, tmp_path / "cut", f"data.workers={workers}"))
    a, b = _weights(full), _weights(resumed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    a, b = _weights(full, "ema"), _weights(resumed, "ema")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(x) for x in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if "loss" in r]
    assert steps == [1, 2, 3, 4, 5, 6]
    val = [r["validation"] for r in rows if "validation" in r]
    assert val and set(val[-1]) == {"overall", "datasets", "embodiments"}
    assert 0 < val[-1]["overall"]["mae_pos"] < 0.05  # metres per step, unnormalised
    if workers == 0:  # a checkpoint from before one random-state file per rank resumes too
        cut = train(_cfg(mw_uniact, tmp_path / "old", "optim.max_steps=3"))
        rng = cut / "rng_rank0.pt"
        torch.save({**torch.load(cut / "optimizer.pt"), **torch.load(rng)}, cut / "optimizer.pt")
        rng.unlink()
        old = train(_cfg(mw_uniact, tmp_path / "old"))
        assert all(torch.equal(v, _weights(old)[k]) for k, v in _weights(full).items())


def test_fast_and_flow_heads_train_together(mw_uniact, tmp_path):
    ckpt = train(
        _cfg(
            mw_uniact,
            tmp_path / "both",
            "policy.head=both",
            "optim.max_steps=3",
            "policy.fast_vocab=256",
        )
    )
    rows = [json.loads(x) for x in (tmp_path / "both" / "metrics.jsonl").read_text().splitlines()]
    assert all("fast" in r and "flow" in r for r in rows if "loss" in r)
    fast = [r["validation_fast"] for r in rows if "validation_fast" in r][-1]
    assert fast["chunks"] == 16 and "decode_failures" in fast  # counted: see the next test
    assert (ckpt / "fast_tokenizer" / "tokenizer.json").is_file()


def test_fast_validation_counts_the_chunks_that_do_not_decode(mw_uniact, tmp_path):
    # A stand-in head that answers one chunk in four with a sequence that cannot decode and the
    # rest with the tokenizer's own encoding of the truth: exactly those must be counted as
    # failures, and the MAE over the others is FAST's quantisation error alone.
    from abot.policy.data import Data
    from abot.policy.validation import validate_fast
    from abot_core.fast import FastTokenizer

    cfg = _cfg(
        mw_uniact,
        tmp_path / "fast",
        "policy.head=fast",
        "optim.max_steps=1",
        "policy.fast_vocab=256",
    )
    train(cfg)
    tok = FastTokenizer.load(tmp_path / "fast" / "fast_tokenizer")
    data = Data(cfg, 0, 1)

    class Answers(torch.nn.Module):
        def sample_tokens(self, batch):
            codes = tok.encode(batch["action"].double().numpy())
            bad = [tok.bpe_vocab_size + 5] * 3
            return [bad if i % 4 == 0 else c for i, c in enumerate(codes)]

    fast = validate_fast(Answers(), data, cfg, tok)
    assert fast["chunks"] == 16 and fast["decode_failures"] == 4
    assert 0 < fast["mae"] < 0.05


def test_sft_starts_from_a_checkpoint(mw_uniact, tmp_path):
    first = train(_cfg(mw_uniact, tmp_path / "pre", "optim.max_steps=3", "optim.ema=0"))
    sft = _cfg(
        mw_uniact,
        tmp_path / "sft",
        "optim.max_steps=1",
        "optim.lr=0",
        "optim.min_lr=0",
        "optim.warmup=1",
        f"init={first}",
        "policy.dropout=0.1",
        "optim.action_noise=0.05",
        "optim.ema=0",
    )
    after = train(sft)
    a, b = _weights(first), _weights(after)
    assert all(torch.equal(a[k], b[k]) for k in a)  # lr 0: the weights are the checkpoint's


@pytest.mark.slow
def test_ddp_ranks_end_with_identical_weights_and_resume_exactly(mw_uniact, tmp_path):
    """Two ranks, two micro-batches per optimiser step: the first accumulates without a
    gradient all-reduce (DDP's no_sync, counted), the second syncs. The same run cut after the
    step-2 checkpoint and resumed ends with the same weights: each rank resumes its own random
    states (its own sample noise), not rank 0's."""
    script = tmp_path / "ddp.py"
    script.write_text(
        "import sys, torch\n"
        "from safetensors.torch import save_file\n"
        "from abot.policy.config import TrainConfig, override\n"
        "from abot.policy.train import close_process_group, run\n"
        "DDP = torch.nn.parallel.DistributedDataParallel\n"
        "inner, no_sync, init, unused = [], DDP.no_sync, DDP.__init__, []\n"
        "DDP.no_sync = lambda self: inner.append(1) or no_sync(self)\n"
        "DDP.__init__ = lambda self, m, **k: unused.append(k['find_unused_parameters']) or "
        "init(self, m, **k)\n"
        "for name, steps in (('whole', 4), ('cut', 2), ('cut', 4)):\n"
        "    inner.clear()\n"
        f"    cfg = override(TrainConfig(), ['data.path={mw_uniact}', f'out={tmp_path}/{{name}}', "
        "'policy.size=tiny', 'data.batch_size=4', f'optim.max_steps={steps}', "
        "'policy.k_draws=1', 'optim.accumulate=2', 'log.val_every=100', 'log.ckpt_every=2', "
        "'log.progress=false'])\n"
        "    ckpt, model = run(cfg)\n"
        "    rank = torch.distributed.get_rank()\n"
        "    save_file({k: v.contiguous() for k, v in model.state_dict().items()},"
        " f'{cfg.out}/rank{rank}.safetensors')\n"
        "    open(f'{cfg.out}/inner{rank}', 'w').write(str(len(inner)))\n"
        "    open(f'{cfg.out}/unused{rank}', 'w').write(str(unused[-1]))\n"
        "close_process_group()\n"
    )
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run(
        # --standalone: a rendezvous on a free local port (a fixed one can be taken)
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            str(script),
        ],
        check=True,
        env=env,
        cwd=ROOT,
        timeout=300,
    )
    from safetensors.torch import load_file

    whole, cut = tmp_path / "whole", tmp_path / "cut"
    r0, r1 = (load_file(str(whole / f"rank{r}.safetensors")) for r in (0, 1))
    assert r0.keys() == r1.keys() and all(torch.equal(r0[k], r1[k]) for k in r0)
    assert [(whole / f"inner{r}").read_text() for r in (0, 1)] == ["4", "4"]  # one per step
    assert [(cut / f"inner{r}").read_text() for r in (0, 1)] == ["2", "2"]  # steps 3 and 4
    # Every parameter gets a gradient here, so DDP is not asked to search for unused ones.
    assert [(whole / f"unused{r}").read_text() for r in (0, 1)] == ["False", "False"]
    step2 = whole / "checkpoints" / "step_0000002"
    assert sorted(p.name for p in step2.glob("rng_rank*.pt")) == ["rng_rank0.pt", "rng_rank1.pt"]
    resumed = load_file(str(cut / "rank1.safetensors"))
    assert all(torch.equal(resumed[k], r0[k]) for k in r0)
    saved = _weights(latest_checkpoint(whole))
    assert all(torch.equal(saved[k], r0[k]) for k in r0)
    assert json.loads((latest_checkpoint(cut) / "state.json").read_text())["step"] == 4


def test_a_saved_policy_loads_back_without_the_trainer_files(mw_uniact, tmp_path):
    from abot.policy.inference import TrainedPolicy
    from abot.policy.model import AMLPolicy

    ckpt = train(_cfg(mw_uniact, tmp_path / "run", "optim.max_steps=3"))
    policy = AMLPolicy.from_pretrained(ckpt)  # the EMA weights, in eval mode
    ema = _weights(ckpt, "ema")
    assert not policy.training and policy.state_dict().keys() == ema.keys()
    assert all(torch.equal(policy.state_dict()[k], ema[k]) for k in ema)
    # Exported alone (no optimizer, no trainer state), it serves the same actions.
    out = tmp_path / "exported"
    info = read_policy_file(ckpt)
    policy.save_pretrained(out, ckpt, (info["mode"], info["level"]))
    assert sorted(p.name for p in out.iterdir()) == [
        "abot_sources.json",
        "abot_stats.json",
        "model.safetensors",
        "policy.json",
    ]
    state = np.zeros(39)
    state[:4] = [0.0, 0.6, 0.2, 1.0]
    images = {"corner": np.zeros((32, 32, 3), np.uint8)}
    obs = {"state": state, "instruction": "reach the goal", "images": images}
    a = TrainedPolicy(ckpt, steps=2).predict(obs)
    b = TrainedPolicy(out, steps=2).predict(obs)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(FileNotFoundError, match="not a saved policy"):
        AMLPolicy.from_pretrained(tmp_path)


@pytest.mark.slow
def test_trained_policy_predicts_native_actions_and_runs_closed_loop(mw_uniact, tmp_path):
    from abot.data.loader import UniActDataset
    from abot.policy.inference import TrainedPolicy
    from abot.policy.validation import validation_mae
    from abot.sim.evaluate import closed_loop
    from abot_core.codec import to_unified

    ckpt = train(_cfg(mw_uniact, tmp_path / "run", "optim.max_steps=3"))
    policy = TrainedPolicy(ckpt, steps=2, execute=4)
    assert policy.sim_cameras == ("corner",) and policy.cfg.image_size == 32
    state = np.zeros(39)
    state[:4] = [0.0, 0.6, 0.2, 1.0]
    obs = {
        "state": state,
        "instruction": "reach the goal",
        "images": {"corner": np.zeros((48, 48, 3), np.uint8)},
    }  # resized to 32
    policy.reset("reach-v3", "reach the goal", 0)
    u = policy.predict_unified(obs)
    policy.reset("reach-v3", "reach the goal", 0)
    native = policy.predict(obs)
    assert u.shape == (16, 14) and native.shape == (16, 4)
    back, _ = to_unified(native, np.repeat(state[None], 16, 0), policy.spec)
    np.testing.assert_allclose(back[:, 7:10], u[:, 7:10], atol=1e-9)  # positions round-trip
    assert np.all(u[:, :7] == 0)  # the left arm is padding
    policy.reset("reach-v3", "reach the goal", 0)
    assert policy.act(obs).shape == (1, 4)
    with pytest.raises(ValueError, match="observation\\['state'\\]"):
        policy.predict({**obs, "state": np.zeros(5)})
    mae = validation_mae(ckpt)
    ds = UniActDataset(mw_uniact)
    assert set(mae["datasets"]) == {d["name"] for d in ds.meta["datasets"]}
    summary = closed_loop(
        ckpt,
        "metaworld",
        ("reach-v3",),
        1,
        tmp_path / "eval",
        workers=1,
        progress=False,
        time_limit=120,
    )
    r = json.loads((tmp_path / "eval" / "results.jsonl").read_text().splitlines()[0])
    assert summary["overall"]["episodes"] == 1 and r["steps"] > 0
    assert r["success"] or r["reason"].startswith("not solved")  # ran to the end, no fault


def test_the_mlp_floor_trains_validates_and_serves_like_the_flow_policy(mw_uniact, tmp_path):
    from abot.policy.inference import TrainedPolicy

    cfg = _cfg(
        mw_uniact, tmp_path / "mlp", "optim.max_steps=3", "policy.head=mlp", "policy.t_eps=0.1"
    )
    ckpt = train(cfg)
    rows = [json.loads(x) for x in (tmp_path / "mlp" / "metrics.jsonl").read_text().splitlines()]
    losses = [r for r in rows if "loss" in r]
    assert losses and all(r["mlp"] == r["loss"] and "flow" not in r for r in losses)
    assert all(0.0 <= r["clipped_share"] <= 1.0 for r in losses)
    val = [r["validation"] for r in rows if "validation" in r][-1]
    assert 0 < val["overall"]["mae_pos"] < 0.05
    state = read_policy_file(ckpt)
    assert state["policy"]["head"] == "mlp" and state["policy"]["t_eps"] == 0.1  # recorded
    policy = TrainedPolicy(ckpt)
    obs = {
        "state": np.r_[0.0, 0.6, 0.2, 1.0, np.zeros(35)],
        "instruction": "reach the goal",
        "images": {"corner": np.zeros((32, 32, 3), np.uint8)},
    }
    u = policy.predict_unified(obs)
    assert u.shape == (16, 14) and np.all(u[:, :7] == 0) and np.isfinite(u).all()


def test_state_dropout_hides_proprioception_from_the_action_expert():
    from abot.policy.config import PolicyConfig
    from abot.policy.model import AMLPolicy

    batch = _batch(b=3)
    big = {"observation.state": torch.randn(4000, 14, generator=torch.Generator().manual_seed(1))}
    half = AMLPolicy(PolicyConfig(size="tiny", horizon=4, state_dropout=0.5))
    with torch.no_grad():
        half.null_state.fill_(7.0)
    seen = half.train().expert_state(big, torch.device("cpu"), torch.Generator().manual_seed(2))
    dropped = (seen == 7.0).all(1)
    assert abs(dropped.float().mean().item() - 0.5) < 0.03
    assert torch.equal(seen[~dropped], big["observation.state"][~dropped])
    # Below 1 the state is always seen at inference; at 1 never, so samples ignore it.
    assert torch.equal(
        half.eval().expert_state(big, torch.device("cpu"), None), big["observation.state"]
    )
    never = AMLPolicy(PolicyConfig(size="tiny", horizon=4, state_dropout=1.0)).eval()
    plain = AMLPolicy(PolicyConfig(size="tiny", horizon=4)).eval()
    torch.manual_seed(4)
    with torch.no_grad():  # zero-initialised outputs would ignore every input
        for p in [*never.parameters(), *plain.parameters()]:
            p.normal_(0.0, 0.2)
    other = dict(batch, **{"observation.state": batch["observation.state"] + 3.0})
    a = never.sample(batch, generator=torch.Generator().manual_seed(3))
    b = never.sample(other, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    assert plain.null_state is None
    a = plain.sample(batch, generator=torch.Generator().manual_seed(3))
    assert not torch.allclose(a, plain.sample(other, generator=torch.Generator().manual_seed(3)))
    with pytest.raises(ValueError, match="state_dropout must be in"):
        PolicyConfig(state_dropout=1.5)
    with pytest.raises(ValueError, match="state_token"):
        PolicyConfig(state_dropout=0.5, state_token=True)


class _GeneratorOnItsDevice(torch.overrides.TorchFunctionMode):
    """A draw with an explicit generator must be on the generator's device, as CUDA requires;
    CPU and meta tensors would not check it themselves."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        g = kwargs.get("generator")
        if g is not None and torch.device(kwargs.get("device") or "cpu").type != g.device.type:
            raise RuntimeError(f"{func.__name__}: a {g.device} generator on {kwargs['device']}")
        return func(*args, **kwargs)


@pytest.mark.parametrize("head", ["flow", "mlp"])
def test_training_and_sampling_off_the_cpu_draw_from_the_cpu_generator(head):
    """The trainer's generator is a CPU one; on another device (meta here, CUDA on a GPU) every
    draw of a training step and of sampling must still be made on the CPU and moved."""
    from abot.policy.config import PolicyConfig
    from abot.policy.model import AMLPolicy

    cfg = PolicyConfig(size="tiny", horizon=4, state_dropout=0.5, head=head)
    model = AMLPolicy(cfg).to("meta")
    batch = _batch(b=2)
    batch["action"] = torch.zeros(2, 4, 14)
    batch["action_mask"] = torch.ones(2, 4, 14, dtype=torch.bool)
    with _GeneratorOnItsDevice():
        loss = model.train()(batch, torch.Generator().manual_seed(0))["loss"]
        chunk = model.eval().sample(batch, generator=torch.Generator().manual_seed(0))
    assert loss.device.type == "meta" and chunk.shape == (2, 4, 14)


def test_a_saved_config_loads_back_unchanged(tmp_path):
    from abot.policy.config import RECIPES, from_dict, load_config, settings_help, to_dict

    picked = TrainConfig(data=DataConfig(path="d", cameras=("main",)))
    for cfg in (TrainConfig(), *RECIPES.values(), picked):
        saved = json.loads(json.dumps(to_dict(cfg)))  # as train() writes config.json
        assert from_dict(TrainConfig, saved) == cfg
        path = tmp_path / "config.json"
        path.write_text(json.dumps(saved))
        assert load_config(str(path)) == cfg
    assert to_dict(TrainConfig())["data"]["cameras"] is None
    assert from_dict(TrainConfig, {"data": {"cameras": None}}).data.cameras is None
    (tmp_path / "part.yaml").write_text("optim:\n  lr: 1.0e-4\npolicy: {size: tiny}\n")
    part = load_config(str(tmp_path / "part.yaml"))
    assert (part.optim.lr, part.policy.size, part.data) == (1e-4, "tiny", DataConfig())
    with pytest.raises(ValueError, match="config: no setting bogus"):
        from_dict(TrainConfig, {"bogus": 1})
    with pytest.raises(ValueError, match="config: optim.max_steps = '3' is not an integer"):
        from_dict(TrainConfig, {"optim": {"max_steps": "3"}})
    with pytest.raises(ValueError, match="config: optim is a section"):
        from_dict(TrainConfig, {"optim": 3})
    # A flat config from before the sections says so.
    with pytest.raises(ValueError, match="data is a section .* before its settings had sections"):
        from_dict(TrainConfig, {"data": "runs/x/uniact", "lr": 1e-3})
    text = settings_help()
    assert "  optim.lr               0.0003\n" in text
    assert "  policy.cameras         ()  (read from the data)" in text
    leaves = settings(TrainConfig)
    assert len(leaves) > 50 and all(f"\n  {name} " in text for name, _ in leaves)


def test_bad_settings_are_refused_before_any_data_is_read(tmp_path, capsys):
    from abot.cli import main

    missing = str(tmp_path / "no-such-dataset")
    for pair, why in (
        ("policy.prediction=bogus", "prediction must be one of"),
        ("data.norm=zscore", "norm must be one of"),
        ("data.batch_size=0", "batch_size must be >= 1"),
        ("optim.ema=1.5", "ema must be in [0, 1)"),
        ("parallel=zero3", "parallel must be one of ('ddp', 'fsdp')"),
    ):
        assert main(["train", "--data", missing, "--set", pair]) == 2
        err = capsys.readouterr().err
        assert why in err and "no-such-dataset" not in err, err
    # A run's own config.json, cameras=None included, is accepted back by --config.
    path = tmp_path / "config.json"
    path.write_text(
        json.dumps({"data": {"cameras": None, "path": missing}, "optim": {"max_steps": 1}})
    )
    assert main(["train", "--config", str(path)]) == 2
    assert "no-such-dataset" in capsys.readouterr().err  # it got as far as the data


def _grads(policy, batch, checkpointing):
    policy.set_grad_checkpointing(checkpointing)
    policy.zero_grad(set_to_none=True)
    torch.manual_seed(0)  # dropout
    loss = policy(batch, torch.Generator().manual_seed(1))["loss"]
    loss.backward()
    return loss.detach(), {
        n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None
    }


def test_activation_checkpointing_gives_the_same_gradients(tmp_path):
    """Recomputing the DiT blocks' and the VLM's activations in the backward pass changes
    memory, not the gradients (dropout included: checkpointing replays the RNG)."""
    pytest.importorskip("transformers")
    from vlm_fixture import tiny_qwen3_vl

    from abot.policy.model import AMLPolicy

    folder = tiny_qwen3_vl(tmp_path / "qwen")
    cfg = PolicyConfig(
        size="tiny", features=f"vlm:{folder}", cameras=("main",), action_queries=4, dropout=0.1
    )
    policy = AMLPolicy(cfg).train()
    with torch.no_grad():  # the zero-initialised output layers would pass no gradient
        for p in policy.parameters():
            if not p.abs().sum():
                p.normal_(0, 0.02)
    batch = _batch(b=2, size=64)
    batch["action"] = torch.randn(2, 16, 14)
    batch["action_mask"] = torch.ones(2, 16, 14, dtype=torch.bool)
    loss, plain = _grads(policy, batch, False)
    loss_ckpt, ckpt = _grads(policy, batch, True)
    assert policy.features.vlm.is_gradient_checkpointing and policy.flow.model.grad_checkpointing
    assert torch.equal(loss, loss_ckpt) and plain.keys() == ckpt.keys()
    assert any("vlm" in n for n in plain) and any("blocks" in n for n in plain)
    for name, g in plain.items():  # the same operations, recomputed: equal to rounding
        torch.testing.assert_close(ckpt[name], g, rtol=1e-5, atol=1e-7, msg=name)
    policy.set_grad_checkpointing(False)
    assert not policy.features.vlm.is_gradient_checkpointing


def test_gradient_accumulation_matches_one_large_batch(mw_uniact, tmp_path):
    """Two micro-batches of 4 per optimiser step are one step on the same 8 samples: the same
    loss, pre-clip gradient norm and weights, and the schedule counts optimiser steps."""
    runs = {}
    for name, pairs in (
        ("one", ["data.batch_size=8"]),
        ("two", ["data.batch_size=4", "optim.accumulate=2"]),
    ):
        ckpt = train(
            _cfg(
                mw_uniact,
                tmp_path / name,
                "policy.head=mlp",  # a deterministic loss: no noise or time draws
                "optim.max_steps=3",
                "optim.ema=0",
                "log.val_every=100",
                *pairs,
            )
        )
        rows = [
            json.loads(x) for x in (tmp_path / name / "metrics.jsonl").read_text().split("\n") if x
        ]
        runs[name] = ([r for r in rows if "loss" in r], _weights(ckpt))
    (one, w1), (two, w2) = runs["one"], runs["two"]
    assert [r["step"] for r in two] == [1, 2, 3] and [r["lr"] for r in two] == [
        r["lr"] for r in one
    ]
    for a, b in zip(one, two, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5)
        assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-4)
    for k in w1:
        torch.testing.assert_close(w2[k], w1[k], rtol=1e-4, atol=1e-6, msg=k)


def test_the_vlm_processor_runs_in_the_loader_workers(mw_uniact, tmp_path):
    """The training loader hands the step the VLM's inputs as tensors, made in its worker; the
    condition tokens are those of the same batch processed on the spot (inference's path)."""
    pytest.importorskip("transformers")
    from vlm_fixture import tiny_qwen3_vl

    from abot.data.loader import UniActDataset, make_loader
    from abot.policy.vlm import VLM_KEYS, VLMFeatures

    features = VLMFeatures.from_pretrained(
        tiny_qwen3_vl(tmp_path / "qwen"), cameras=("main",), image_size=32
    ).eval()
    ds = UniActDataset(mw_uniact)

    def where(batch):  # runs in the worker (forked), so its pid is not ours
        batch = features.inputs(batch)
        batch["pid"] = torch.full((len(batch["action"]),), os.getpid())
        return batch

    prepared = next(iter(make_loader(ds, 4, num_workers=1, transform=where)))
    raw = next(iter(make_loader(ds, 4)))
    pids = set(prepared["pid"].tolist())
    assert pids and os.getpid() not in pids
    assert all(torch.is_tensor(prepared[k]) for k in VLM_KEYS)
    assert VLM_KEYS[0] not in raw
    with torch.no_grad():
        a, ma = features(prepared)
        b, mb = features(raw)
    assert torch.equal(ma, mb)
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_the_ddp_probe_finds_parameters_a_step_leaves_without_gradient(mw_uniact, tmp_path):
    """Features from the VLM's intermediate layer leave its last layer out of the loss: DDP
    must then search for unused parameters; from the last layer it need not. The probe leaves
    every random state as it found it."""
    pytest.importorskip("transformers")
    from vlm_fixture import tiny_qwen3_vl

    from abot.policy.data import Data
    from abot.policy.model import AMLPolicy
    from abot.policy.train import _unused_parameters

    folder = tiny_qwen3_vl(tmp_path / "qwen")
    cfg = _cfg(mw_uniact, tmp_path / "run", "data.batch_size=2")
    data = Data(cfg, 0, 1)
    for layer, expected in (("last", False), ("intermediate", True)):
        pcfg = PolicyConfig(
            size="tiny", features=f"vlm:{folder}", cameras=data.cameras, vlm_layer=layer
        )
        model = AMLPolicy(pcfg).train()
        gen = torch.Generator().manual_seed(3)
        before = torch.get_rng_state(), gen.get_state()
        assert _unused_parameters(model, data, cfg, gen, None, model.features.inputs) is expected
        assert torch.equal(before[0], torch.get_rng_state())
        assert torch.equal(before[1], gen.get_state())
        assert all(p.grad is None for p in model.parameters())
