"""Training at the report's scale: a Qwen3-VL-4B-shaped VLM (its published configuration, random
weights: nothing is downloaded) with the base DiT expert, sharded with FSDP2 as ``parallel=fsdp``
does, timed per optimiser step (forward, backward, AdamW) with and without activation
checkpointing at a few micro-batch sizes. Two cameras at 224x224 and a short instruction per
sample, chunk 16, bf16 on a GPU (fp32 master weights and reductions).

    torchrun --nproc_per_node 1 benches/bench_train_scale.py --shapes 4b --micro 1 2 4   # GPU
    torchrun --nproc_per_node 2 benches/bench_train_scale.py                            # CPU
    python benches/bench_train_scale.py --flops      # the 4b shapes' FLOPs per sample, on a CPU

On a CPU it runs the tiny shapes (a 0.6 M-parameter Qwen3-VL, the tiny DiT, 64x64 images) to
check the code path; its times say nothing about a GPU. Prints one markdown row per setting:
step time, samples/s over all ranks, and peak GPU memory per rank.

``--flops`` needs no GPU and no process group: it builds the 4b shapes in bf16 (about 9 GB of
memory) and counts the matrix-multiply and attention FLOPs of one sample's forward pass with
torch's ``FlopCounterMode``, per module.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "policy"))

# Qwen3-VL-4B-Instruct's config.json (text and vision towers).
QWEN3_VL_4B = {
    "text_config": dict(
        hidden_size=2560,
        intermediate_size=9728,
        num_hidden_layers=36,
        num_attention_heads=32,
        num_key_value_heads=8,
        head_dim=128,
        vocab_size=151936,
        rope_theta=5_000_000,
        rope_scaling={
            "rope_type": "default",
            "mrope_section": [24, 20, 20],
            "mrope_interleaved": True,
        },
        tie_word_embeddings=True,
    ),
    "vision_config": dict(
        depth=24,
        hidden_size=1024,
        intermediate_size=4096,
        num_heads=16,
        out_hidden_size=2560,
        patch_size=16,
        spatial_merge_size=2,
        temporal_patch_size=2,
        num_position_embeddings=2304,
        deepstack_visual_indexes=[5, 11, 17],
    ),
}


def build(shapes: str, device: torch.device, image: int) -> torch.nn.Module:
    from transformers import AutoProcessor, Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from vlm_fixture import tiny_qwen3_vl

    from abot.policy.config import PolicyConfig
    from abot.policy.model import AMLPolicy
    from abot.policy.vlm import VLMFeatures

    # The tiny fixture's processor (tokenizer and image processor) serves both shapes.
    folder = tiny_qwen3_vl(Path(tempfile.mkdtemp(prefix="abot-bench-qwen-")))
    processor = AutoProcessor.from_pretrained(folder, local_files_only=True)
    processor.image_processor.min_pixels = processor.image_processor.max_pixels = image * image
    if shapes == "tiny":
        vlm = Qwen3VLForConditionalGeneration.from_pretrained(folder, local_files_only=True)
        size = "tiny"
    else:
        tok = processor.tokenizer
        ids = {
            k: tok.convert_tokens_to_ids(t)
            for k, t in (
                ("image_token_id", "<|image_pad|>"),
                ("video_token_id", "<|video_pad|>"),
                ("vision_start_token_id", "<|vision_start|>"),
                ("vision_end_token_id", "<|vision_end|>"),
            )
        }
        with device:
            vlm = Qwen3VLForConditionalGeneration(Qwen3VLConfig(**QWEN3_VL_4B, **ids))
        size = "base"
    cfg = PolicyConfig(size=size, features="embedded", cameras=("main", "wrist"))
    features = VLMFeatures(vlm.model, processor, ("main", "wrist"))
    return AMLPolicy(cfg, features=features).to(device)


def batch(b: int, image: int, device: torch.device) -> dict:
    g = torch.Generator().manual_seed(0)
    out = {
        "instruction": ["pick up the cube"] * b,
        "observation.state": torch.randn(b, 14, generator=g),
        "camera_mask": torch.ones(b, 2, dtype=torch.bool),
        "action": torch.randn(b, 16, 14, generator=g),
        "action_mask": torch.ones(b, 16, 14, dtype=torch.bool),
    }
    for c in ("main", "wrist"):
        out[f"observation.images.{c}"] = torch.randint(
            0, 255, (b, 3, image, image), generator=g, dtype=torch.uint8
        )
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in out.items()}


def count_flops(image: int) -> None:
    from torch.utils.flop_counter import FlopCounterMode

    torch.set_default_dtype(torch.bfloat16)
    model = build("4b", torch.device("cpu"), image)
    params = {
        "VLM": sum(p.numel() for p in model.features.parameters()),
        "all": sum(p.numel() for p in model.parameters()),
    }
    data = batch(1, image, torch.device("cpu"))
    counter = FlopCounterMode(display=False, depth=4)
    t0 = time.perf_counter()
    # Every module's floating inputs in the weights' dtype (some of ours upcast on purpose);
    # the count does not depend on the dtype.
    cast = torch.nn.modules.module.register_module_forward_pre_hook(
        lambda _, args: tuple(
            a.to(torch.bfloat16) if torch.is_tensor(a) and a.is_floating_point() else a
            for a in args
        )
    )
    with torch.no_grad(), counter:
        model(data, torch.Generator().manual_seed(0))
    cast.remove()
    dt = time.perf_counter() - t0
    total = counter.get_total_flops()
    per_module = counter.get_flop_counts()
    print(
        f"4b shapes, one sample (two {image}x{image} cameras, chunk 16), forward pass counted in "
        f"{dt:.0f} s on {platform.processor() or 'CPU'}, {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, "
        f"torch {torch.__version__}; parameters: VLM {params['VLM'] / 1e9:.2f} B, "
        f"all {params['all'] / 1e9:.2f} B"
    )
    print("| module | forward GFLOPs per sample |")
    print("|---|---|")
    for name in sorted(per_module, key=lambda n: (n.count("."), n)):
        flops = sum(per_module[name].values())
        if name != "Global" and name.count(".") <= 3 and flops >= 1e8:
            print(f"| {name} | {flops / 1e9:.1f} |")
    print(f"| total | {total / 1e9:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shapes", choices=["tiny", "4b"], default=None)
    ap.add_argument("--micro", nargs="*", type=int, default=[1, 2, 4])
    ap.add_argument("--steps", type=int, default=5, help="timed steps after 2 warm-up steps")
    ap.add_argument("--flops", action="store_true", help="count the 4b shapes' FLOPs and stop")
    args = ap.parse_args()
    if args.flops:
        count_flops(224)
        return
    from abot.policy import parallel

    torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
    cuda = torch.cuda.is_available()
    device = (
        torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))) if cuda else torch.device("cpu")
    )
    if cuda:
        torch.cuda.set_device(device)
    shapes = args.shapes or ("4b" if cuda else "tiny")
    image = 224 if shapes == "4b" else 64
    model = build(shapes, device, image)
    params = sum(p.numel() for p in model.parameters())
    parallel.fully_shard_policy(model, device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5, betas=(0.9, 0.95))
    model.train()
    rows = []
    for ckpt in (False, True):
        model.set_grad_checkpointing(ckpt)
        for b in args.micro:
            data = batch(b, image, device)
            gen = torch.Generator().manual_seed(rank)
            if cuda:
                torch.cuda.reset_peak_memory_stats()
            try:
                for i in range(2 + args.steps):
                    if i == 2:
                        if cuda:
                            torch.cuda.synchronize()
                        t0 = time.perf_counter()
                    opt.zero_grad(set_to_none=True)
                    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cuda):
                        loss = model(data, gen)["loss"]
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
                    opt.step()
                if cuda:
                    torch.cuda.synchronize()
                dt = (time.perf_counter() - t0) / args.steps
                peak = torch.cuda.max_memory_allocated() / 2**30 if cuda else float("nan")
                rows.append((ckpt, b, f"{dt:.3f}", f"{b * world / dt:.1f}", f"{peak:.1f}"))
            except torch.OutOfMemoryError:
                rows.append((ckpt, b, "out of memory", "-", "-"))
                opt.zero_grad(set_to_none=True)
                torch.cuda.empty_cache()
    if rank == 0:
        where = torch.cuda.get_device_name(device) if cuda else platform.processor() or "CPU"
        print(
            f"{shapes} shapes ({params / 1e9:.2f} B parameters), {world} rank(s) on {where}, "
            f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, torch {torch.__version__}"
        )
        print(
            "| activation checkpointing | micro-batch per rank | step (s) | samples/s "
            "| peak memory (GiB) |"
        )
        print("|---|---|---|---|---|")
        for r in rows:
            print(f"| {'on' if r[0] else 'off'} | {r[1]} | {r[2]} | {r[3]} | {r[4]} |")
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
