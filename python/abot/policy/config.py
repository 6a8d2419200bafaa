"""The settings of a policy and of a training run, and the named recipes (no torch here, so
that the command line and a config check are quick).

A :class:`TrainConfig` nests one section per concern — :class:`PolicyConfig` (the network and
its objective), :class:`DataConfig`, :class:`OptimConfig`, :class:`LogConfig` — and every
section checks its values when built, before any data is read. Configs are (de)serialised with
draccus, so a run's saved ``config.json`` loads back unchanged (:func:`from_dict`), and every
command takes overrides one way: ``--set section.key=value``, the value written in YAML
(``policy.size=tiny``, ``optim.lr=1e-4``, ``data.cameras=[main,wrist]``,
``data.cameras=null``).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from types import NoneType, UnionType
from typing import Any, TypeVar

import draccus
from draccus.cfgparsing import parse_string

SIZES = ("tiny", "small", "base")  # abot.policy.dit.CONFIGS
PREDICTIONS = ("aml", "v_pred", "a_pred")
SCHEDULES = ("beta", "logit_normal")
HEADS = ("flow", "fast", "both", "mlp")
# The strategies of abot.data.sampling.frame_probabilities, and the levels "multilevel"
# balances inside a dataset.
STRATEGIES = ("frame", "trajectory", "task", "embodiment", "multilevel")
INNER = ("task", "embodiment", "trajectory")
NORMS = ("min_max", "quantile", "mean_std")
SPLITS = ("random", "per_task", "per_embodiment")  # abot.data.split.KINDS

# PolicyConfig fields the trainer reads from the dataset (and the fitted FAST tokenizer); a
# training config leaves them at their defaults and chooses with the data section instead.
FROM_DATA = {
    "cameras": "data.cameras",
    "vocabulary": "the dataset's instructions",
    "image_size": "data.image_size",
    "native_state": "data.native_state",
    "fast_len": "the fitted FAST tokenizer",
}


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes the network's shape and its training objective."""

    size: str = "small"
    horizon: int = 16
    prediction: str = "aml"
    # Logit-normal times, not the released Beta(1.5, 1): in the recipe ablation (docs/results.md)
    # Beta clipped 99 % of AML's steps and left it last; logit-normal gained AML 17 points
    # closed-loop on each of three seeds and cut its position error from 4.4 to 2.5 mm/step.
    schedule: str = "logit_normal"
    k_draws: int = 4
    t_eps: float = 0.05  # AML's clamp of 1 - tau in the loss's denominator
    steps: int = 4  # Euler steps for validation and inference
    head: str = "flow"  # "flow", "fast", "both" or "mlp"
    features: str = "embedded"  # or "vlm:<local folder>"
    vlm_layer: str = "last"  # VLM features: "last", "intermediate" or "all"
    action_queries: int = 0  # VLM features: learned queries appended to the prompt
    # Optional 3D stream: "package.module:function" returning (encoder module, its token width);
    # the encoder maps a batch to (B, L3, width) tokens (VGGT when a user has it).
    encoder3d: str = ""
    fusion: str = "cross_attn"  # "cross_attn", "concat" or "qformer"
    state_token: bool = False
    shift: int = 0  # random-shift augmentation in pixels; 4 px lost to 0 (docs/results.md)
    dropout: float = 0.0
    # Share of training samples whose proprioception the action expert does not see (a learned
    # stand-in instead); 1 drops it at inference too. From a fixed start, the hand's position
    # along an expert's path gives away where it is heading, and an image policy that learns
    # that shortcut never looks for its goal (docs/results.md, "proprioception").
    state_dropout: float = 0.0
    fast_scale: float = 10.0  # FAST quantisation scale
    fast_vocab: int = 1024  # FAST vocabulary (the trainer sets the fitted tokenizer's)
    # From the data (FROM_DATA):
    cameras: tuple[str, ...] = ()
    vocabulary: tuple[str, ...] = ()
    image_size: int = 0  # (square) training images; others are resized at inference
    native_state: int = 0  # width of observation.native_state given as a token (0 off)
    fast_len: int = 0  # longest FAST sequence the token head decodes

    def __post_init__(self) -> None:
        _one_of(self, size=SIZES, prediction=PREDICTIONS, schedule=SCHEDULES, head=HEADS)
        if not 0.0 <= self.state_dropout <= 1.0:
            raise ValueError(f"state_dropout must be in [0, 1], got {self.state_dropout}")
        if self.state_dropout and self.state_token:
            raise ValueError(
                "state_dropout hides the state from the action expert only; "
                "with state_token the features would still show it"
            )
        _at_least(self, 1, "horizon", "steps", "k_draws")
        if not 0.0 < self.t_eps < 1.0:
            raise ValueError(f"t_eps must be in (0, 1), got {self.t_eps}")
        if not (self.features == "embedded" or self.features.startswith("vlm:")):
            raise ValueError(f"features must be 'embedded' or 'vlm:FOLDER', got {self.features!r}")
        if self.native_state and self.features != "embedded":
            raise ValueError(
                f"native_state: only the embedded features take a native-state token, not "
                f"{self.features!r}"
            )


@dataclass(frozen=True)
class DataConfig:
    """The dataset, what the loader gives the policy, and how frames are drawn."""

    path: str = ""  # the UniACT dataset folder
    cameras: tuple[str, ...] | None = None  # default: all of the dataset's
    image_size: int = 0  # square size the loader resizes every camera to (0: as stored)
    native_state: bool = False  # a token of the source's own (privileged) state vector
    sampling: str = "multilevel"
    inner: str = "task"
    norm: str = "min_max"
    val_split: str = "per_task:1"  # SplitRule KIND:N for every dataset
    batch_size: int = 64
    workers: int = 0

    def __post_init__(self) -> None:
        _one_of(self, norm=NORMS, sampling=STRATEGIES, inner=INNER)
        _at_least(self, 1, "batch_size")
        _at_least(self, 0, "workers", "image_size")
        kind, _, n = self.val_split.partition(":")
        if kind not in SPLITS or not n.isdigit():
            raise ValueError(
                f"val_split must be KIND:N with KIND one of {SPLITS}, got {self.val_split!r}"
            )


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up and cosine decay, gradient clipping and an optional EMA."""

    max_steps: int = 2000
    lr: float = 3e-4
    min_lr: float = 3e-5
    warmup: int = 100
    weight_decay: float = 0.01
    clip: float = 1.0
    ema: float = 0.0  # decay; 0 off
    action_noise: float = 0.0  # std of noise added to the normalised target chunk (SFT)
    # Micro-batches per optimiser step: the global batch is data.batch_size x accumulate x
    # ranks; max_steps, warmup and the schedule count optimiser steps.
    accumulate: int = 1
    grad_checkpointing: bool = False  # recompute the DiT blocks' and the VLM's activations

    def __post_init__(self) -> None:
        _at_least(self, 1, "max_steps", "accumulate")
        _at_least(self, 0, "warmup", "lr", "min_lr", "weight_decay", "action_noise")
        if self.clip <= 0:
            raise ValueError(f"clip must be > 0, got {self.clip}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")


@dataclass(frozen=True)
class LogConfig:
    """Metrics, validation and checkpoints."""

    log_every: int = 20
    val_every: int = 500
    val_frames: int = 256
    ckpt_every: int = 500
    keep: int = 2  # checkpoints kept
    progress: bool = True

    def __post_init__(self) -> None:
        _at_least(self, 1, "log_every", "val_every", "ckpt_every", "keep")
        _at_least(self, 0, "val_frames")


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run."""

    out: str = "runs/train"
    seed: int = 0
    device: str = "auto"
    init: str = ""  # checkpoint whose weights start the run (stage 2)
    # Under torchrun: "ddp" replicates the model on every rank, "fsdp" shards it (FSDP2).
    parallel: str = "ddp"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def __post_init__(self) -> None:
        _one_of(self, parallel=("ddp", "fsdp"))
        blank = PolicyConfig()
        for name, source in FROM_DATA.items():
            if getattr(self.policy, name) != getattr(blank, name):
                raise ValueError(f"policy.{name} is read from {source}; leave it unset")


def _where(cfg: Any) -> str:
    """The section's prefix in messages (``image_size`` is in two of them)."""
    return _SECTIONS.get(type(cfg), "")


def _one_of(cfg: Any, **allowed: tuple[str, ...]) -> None:
    for name, choices in allowed.items():
        if getattr(cfg, name) not in choices:
            raise ValueError(
                f"{_where(cfg)}{name} must be one of {choices}, got {getattr(cfg, name)!r}"
            )


def _at_least(cfg: Any, low: float, *names: str) -> None:
    for name in names:
        value = getattr(cfg, name)
        if not value >= low:  # NaN fails too
            raise ValueError(f"{_where(cfg)}{name} must be >= {low}, got {value}")


_SECTIONS: dict[type, str] = {
    PolicyConfig: "policy.",
    DataConfig: "data.",
    OptimConfig: "optim.",
    LogConfig: "log.",
}

RECIPES: dict[str, TrainConfig] = {
    "default": TrainConfig(),
    # The report's two stages, at its 224x224 images.
    "pretrain": TrainConfig(
        policy=PolicyConfig(head="both"),
        data=DataConfig(image_size=224),
        optim=OptimConfig(max_steps=20_000, ema=0.999),
    ),
    "sft": TrainConfig(
        policy=PolicyConfig(dropout=0.1),
        data=DataConfig(image_size=224),
        optim=OptimConfig(
            lr=5e-5, min_lr=5e-6, warmup=50, action_noise=0.02, max_steps=5_000, ema=0.999
        ),
    ),
    # make demo: the small policy from two cameras, proprioception and the instruction; two
    # noise draws per sample (not 4) to fit about 20 minutes on 2 CPU cores; half the samples
    # without proprioception, so that the policy looks for its goal (docs/results.md).
    "demo": TrainConfig(
        policy=PolicyConfig(size="small", state_dropout=0.5, k_draws=2),
        data=DataConfig(batch_size=64, workers=1),
        optim=OptimConfig(max_steps=3000, lr=5e-4, min_lr=2e-5, warmup=200, ema=0.995),
        log=LogConfig(log_every=50, val_every=1000, ckpt_every=500),
    ),
}

C = TypeVar("C")


def to_dict(cfg: Any) -> dict[str, Any]:
    """``cfg`` as JSON-ready values (tuples as lists), the form :func:`from_dict` reads."""
    out: dict[str, Any] = draccus.encode(cfg)
    return out


def from_dict(cls: type[C], values: dict[str, Any], origin: str = "config") -> C:
    """A ``cls`` from (possibly partial) nested values, a saved config or overrides merged into
    one: unknown keys, a value of the wrong type (``true`` for a number, text for a list) and a
    value its section rejects raise ValueError naming ``origin`` and the key."""
    _check(cls, values, origin, "")
    try:
        out: C = draccus.decode(cls, values)
    except Exception as e:
        # draccus wraps a section's own ValueError; say that one.
        cause = e
        while cause.__cause__ is not None or cause.__context__ is not None:
            cause = cause.__cause__ or cause.__context__  # type: ignore[assignment]
        raise ValueError(f"{origin}: {cause}") from None
    return out


def load_config(name: str) -> TrainConfig:
    """A recipe by name (:data:`RECIPES`), or a config file: a run's ``config.json`` or any
    JSON or YAML file of (possibly partial) nested settings."""
    from pathlib import Path

    import yaml  # type: ignore[import-untyped]

    if name in RECIPES:
        return RECIPES[name]
    path = Path(name)
    if not path.is_file():
        raise ValueError(f"--config {name!r}: not a recipe {sorted(RECIPES)} or a file")
    try:
        values = yaml.safe_load(path.read_text())  # JSON is YAML
    except yaml.YAMLError as e:
        raise ValueError(f"--config {name}: not JSON or YAML ({e})") from None
    return from_dict(TrainConfig, values or {}, str(path))


def override(cfg: C, pairs: list[str], flag: str = "--set") -> C:
    """``cfg`` with ``KEY=VALUE`` pairs (command-line ``flag``) applied: KEY a dotted path
    (``optim.lr``), VALUE in YAML (``[a,b]`` for a list, ``null`` for none)."""
    values = to_dict(cfg)
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} {pair!r}: expected KEY=VALUE")
        *path, leaf = key.split(".")
        node = values
        for i, part in enumerate(path):
            if not isinstance(node.get(part), dict):
                where = ".".join(path[: i + 1])
                raise ValueError(f"{flag} {pair!r}: {where} is not a section; {_keys(type(cfg))}")
            node = node[part]
        if leaf not in node or isinstance(node[leaf], dict):
            hint = _hint(type(cfg), leaf) if not path else _keys(type(cfg))
            raise ValueError(f"{flag} {pair!r}: no setting {key}; {hint}")
        # Text settings take the text as given ("2024" is a folder name, not a number).
        node[leaf] = raw if isinstance(node[leaf], str) else parse_string(raw)
    return from_dict(type(cfg), values, flag)


def _check(cls: type, values: Any, origin: str, prefix: str) -> None:
    """Strict types where draccus would coerce: it turns text into a list of characters and
    ``true`` into 1."""
    if not isinstance(values, dict):
        raise ValueError(f"{origin}: {prefix.rstrip('.') or 'the config'} must be a mapping")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    for key, value in values.items():
        name = prefix + key
        if key not in known:
            raise ValueError(f"{origin}: no setting {name}; {_hint(cls, key, prefix)}")
        kinds = _kinds(hints[key])
        if len(kinds) == 1 and is_dataclass(kinds[0]):
            if not isinstance(value, dict):
                keys = ", ".join(f.name for f in fields(kinds[0]))
                raise ValueError(
                    f"{origin}: {name} is a section ({keys}), got {value!r} (a config saved "
                    "by abot before its settings had sections?)"
                )
            _check(kinds[0], value, origin, name + ".")  # type: ignore[arg-type]
            continue
        if not any(_fits(value, kind) for kind in kinds):
            want = " or ".join("null" if k is NoneType else _name(k) for k in kinds)
            raise ValueError(f"{origin}: {name} = {value!r} is not {want}")


def _kinds(hint: Any) -> tuple[Any, ...]:
    if isinstance(hint, UnionType) or typing.get_origin(hint) is typing.Union:
        return typing.get_args(hint)
    return (hint,)


def _fits(value: Any, kind: Any) -> bool:
    if kind is NoneType:
        return value is None
    if typing.get_origin(kind) is tuple:
        return isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)
    if kind is float:
        if type(value) is str and _is_float(value):
            value = float(value)
        return type(value) in (int, float) and math.isfinite(value)
    return type(value) is kind


def _is_float(text: str) -> bool:
    # YAML 1.1 reads "1e-4" as text; float() reads it as the number a user meant.
    try:
        float(text)
    except ValueError:
        return False
    return True


def _name(kind: Any) -> str:
    if typing.get_origin(kind) is tuple:
        return "a list of text"
    return {"int": "an integer", "float": "a finite number", "bool": "true or false"}.get(
        kind.__name__, "text"
    )


def _hint(cls: type, key: str, prefix: str = "") -> str:
    near = [n for n, _ in settings(cls, prefix) if n.endswith("." + key)]
    return (f"did you mean {' or '.join(near)}? " if near else "") + _keys(cls, prefix)


def _keys(cls: type, prefix: str = "") -> str:
    return "known: " + ", ".join(name for name, _ in settings(cls, prefix))


def settings(cls: type, prefix: str = "") -> list[tuple[str, Any]]:
    """(dotted name, default) of every setting of ``cls``."""
    hints = typing.get_type_hints(cls)
    out: list[tuple[str, Any]] = []
    for f in fields(cls):
        kind = hints[f.name]
        if is_dataclass(kind):
            out += settings(kind, f"{prefix}{f.name}.")  # type: ignore[arg-type]
        else:
            default = f.default if f.default is not dataclasses.MISSING else None
            out.append((prefix + f.name, default))
    return out


def settings_help() -> str:
    """Every setting of :class:`TrainConfig` with its default, for ``abot train --help``."""
    derived = {f"policy.{name}" for name in FROM_DATA}
    rows = [
        f"  {name:<22} {default!r}" + ("  (read from the data)" if name in derived else "")
        for name, default in settings(TrainConfig)
    ]
    return "settings (--set SECTION.KEY=VALUE, the value in YAML; default shown):\n" + "\n".join(
        rows
    )
