"""The settings of a policy and of a training run, and the named recipes (no torch here, so
that the command line and a config check are quick).

:class:`PolicyConfig` fixes the network's shape and objective; :class:`TrainConfig` holds it
and every data, optimisation and bookkeeping setting of a run. Both check every value when
built, before any data is read; a run's saved ``config.json`` loads back with
:meth:`TrainConfig.from_dict`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

SIZES = ("tiny", "small", "base")  # abot.policy.dit.CONFIGS
PREDICTIONS = ("aml", "v_pred", "a_pred")
SCHEDULES = ("beta", "logit_normal")
HEADS = ("flow", "fast", "both", "mlp")
# The strategies of abot.data.sampling.frame_probabilities, and the levels "multilevel"
# balances inside a dataset.
STRATEGIES = ("frame", "trajectory", "task", "embodiment", "multilevel")
INNER = ("task", "embodiment", "trajectory")
NORMS = ("min_max", "quantile", "mean_std")


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes the network's shape and its training objective."""

    size: str = "small"
    horizon: int = 16
    prediction: str = "aml"
    schedule: str = "logit_normal"  # the trainer's default (train.py says why)
    k_draws: int = 4
    t_eps: float = 0.05
    steps: int = 4  # Euler steps at inference
    head: str = "flow"  # "flow", "fast", "both" or "mlp"
    features: str = "embedded"  # or "vlm:<local folder>"
    vlm_layer: str = "last"  # VLM features: "last", "intermediate" or "all"
    action_queries: int = 0  # VLM features: learned queries appended to the prompt
    # Optional 3D stream: "package.module:function" returning (encoder module, its token width);
    # the encoder maps a batch to (B, L3, width) tokens (VGGT when a user has it).
    encoder3d: str = ""
    fusion: str = "cross_attn"  # "cross_attn", "concat" or "qformer"
    cameras: tuple[str, ...] = ()
    vocabulary: tuple[str, ...] = ()
    state_token: bool = False
    native_state: int = 0  # width of observation.native_state given as a token (0 off)
    image_size: int = 0  # (square) training images; others are resized at inference
    shift: int = 0  # random-shift augmentation in pixels; off: docs/results.md, "shift"
    dropout: float = 0.0
    # Share of training samples whose proprioception the action expert does not see (a learned
    # stand-in instead); 1 drops it at inference too. From a fixed start, the hand's position
    # along an expert's path gives away where it is heading, and an image policy that learns
    # that shortcut never looks for its goal (docs/results.md, "proprioception").
    state_dropout: float = 0.0
    fast_vocab: int = 0  # FAST tokenizer vocabulary (set by the trainer)
    fast_len: int = 0  # longest FAST sequence the token head decodes

    def __post_init__(self) -> None:
        if self.size not in SIZES:
            raise ValueError(f"size must be one of {SIZES}, got {self.size!r}")
        if self.prediction not in PREDICTIONS or self.schedule not in SCHEDULES:
            raise ValueError(
                f"prediction must be one of {PREDICTIONS} and schedule one of {SCHEDULES}, got "
                f"{self.prediction!r}, {self.schedule!r}"
            )
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if not 0.0 <= self.state_dropout <= 1.0:
            raise ValueError(f"state_dropout must be in [0, 1], got {self.state_dropout}")
        if self.state_dropout and self.state_token:
            raise ValueError(
                "state_dropout hides the state from the action expert only; "
                "with state_token the features would still show it"
            )
        if self.horizon < 1 or self.steps < 1:
            raise ValueError(f"horizon and steps must be >= 1, got {self.horizon}, {self.steps}")
        if not (self.features == "embedded" or self.features.startswith("vlm:")):
            raise ValueError(f"features must be 'embedded' or 'vlm:FOLDER', got {self.features!r}")
        if self.native_state and self.features != "embedded":
            raise ValueError(
                f"native_state: only the embedded features take a native-state token, not "
                f"{self.features!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PolicyConfig:
        d = dict(d)
        for k in ("cameras", "vocabulary"):
            d[k] = tuple(d.get(k, ()))
        return PolicyConfig(**d)


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run (every field can be overridden as ``--set key=value``)."""

    data: str = ""
    out: str = "runs/train"
    seed: int = 0
    # policy
    size: str = "small"
    horizon: int = 16
    prediction: str = "aml"
    # Logit-normal times, not the released Beta(1.5, 1): in the recipe ablation (docs/results.md)
    # Beta clipped 99 % of AML's steps and left it last; logit-normal gained AML 17 points
    # closed-loop on each of three seeds (v-pred 19 on seeds 0 and 1) and cut AML's position error
    # from 4.4 to 2.5 mm/step.
    schedule: str = "logit_normal"
    k_draws: int = 4
    t_eps: float = 0.05  # AML's clamp of 1 - tau in the loss's denominator
    steps: int = 4  # Euler steps for validation and inference
    head: str = "flow"
    features: str = "embedded"
    cameras: tuple[str, ...] | None = None  # default: all of the dataset's
    image_size: int = 0  # square size the loader resizes every camera to (0: as stored)
    state_token: bool = False
    native_state: bool = False  # a token of the source's own (privileged) state vector
    vlm_layer: str = "last"
    action_queries: int = 0
    encoder3d: str = ""  # "package.module:function" -> (3D encoder, token width)
    fusion: str = "cross_attn"
    shift: int = 0  # random-shift augmentation; 4 px lost to 0 on both seeds (docs/results.md)
    dropout: float = 0.0
    state_dropout: float = 0.0  # share of samples trained without proprioception (1: never)
    fast_scale: float = 10.0
    fast_vocab: int = 1024
    # data
    sampling: str = "multilevel"
    inner: str = "task"
    norm: str = "min_max"
    val_split: str = "per_task:1"  # SplitRule kind:n for every dataset
    batch_size: int = 64
    workers: int = 0
    # optimisation
    max_steps: int = 2000
    lr: float = 3e-4
    min_lr: float = 3e-5
    warmup: int = 100
    weight_decay: float = 0.01
    clip: float = 1.0
    ema: float = 0.0  # decay; 0 off
    action_noise: float = 0.0  # std of noise added to the normalised target chunk (SFT)
    init: str = ""  # checkpoint whose weights start the run (stage 2)
    # bookkeeping
    log_every: int = 20
    val_every: int = 500
    val_frames: int = 256
    ckpt_every: int = 500
    keep: int = 2
    device: str = "auto"
    progress: bool = True

    def __post_init__(self) -> None:
        # Every value is checked here, before any data is read: the policy's own checks on a
        # config built without data, then the trainer's.
        self.policy_config((), (), 0)
        for name, value, allowed in (
            ("norm", self.norm, NORMS),
            ("sampling", self.sampling, STRATEGIES),
            ("inner", self.inner, INNER),
        ):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        for name in ("batch_size", "max_steps", "log_every", "val_every", "ckpt_every", "keep"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.workers < 0 or self.warmup < 0 or self.val_frames < 0:
            raise ValueError("workers, warmup and val_frames must be >= 0")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")

    @classmethod
    def from_dict(cls, values: dict[str, Any], origin: str = "config") -> TrainConfig:
        """The config a run saved (``config.json``, a checkpoint's ``state.json``): JSON
        values as written (lists become tuples, null stays None); unknown keys are refused."""
        known = {f.name for f in fields(cls)}
        bad = sorted(set(values) - known)
        if bad:
            raise ValueError(f"{origin}: unknown settings {bad}; known: {sorted(known)}")
        typed: dict[str, Any] = {}
        for key, value in values.items():
            value = tuple(value) if isinstance(value, list) else value
            kind = type(getattr(_DEFAULTS, key))
            ok = (
                (key == "cameras" and (value is None or isinstance(value, tuple)))
                or (kind is float and type(value) in (int, float))
                or type(value) is kind
            )
            if not ok:
                raise ValueError(f"{origin}: {key} = {value!r} is not a {kind.__name__}")
            typed[key] = value
        return cls(**typed)

    def policy_config(
        self,
        cameras: tuple[str, ...],
        vocabulary: tuple[str, ...],
        image_size: int,
        native_dim: int = 0,
    ) -> PolicyConfig:
        return PolicyConfig(
            image_size=image_size,
            native_state=native_dim,
            size=self.size,
            horizon=self.horizon,
            prediction=self.prediction,
            schedule=self.schedule,
            k_draws=self.k_draws,
            t_eps=self.t_eps,
            steps=self.steps,
            head=self.head,
            features=self.features,
            cameras=cameras,
            vocabulary=vocabulary,
            state_token=self.state_token,
            shift=self.shift,
            dropout=self.dropout,
            state_dropout=self.state_dropout,
            vlm_layer=self.vlm_layer,
            action_queries=self.action_queries,
            encoder3d=self.encoder3d,
            fusion=self.fusion,
        )


_DEFAULTS = TrainConfig()

RECIPES: dict[str, TrainConfig] = {
    "default": TrainConfig(),
    "pretrain": TrainConfig(head="both", lr=3e-4, max_steps=20_000, ema=0.999),
    "sft": TrainConfig(
        lr=5e-5, min_lr=5e-6, warmup=50, dropout=0.1, action_noise=0.02, max_steps=5_000, ema=0.999
    ),
    # make demo: the small policy from two cameras, proprioception and the instruction; two
    # noise draws per sample (not 4) to fit about 20 minutes on 2 CPU cores; half the samples
    # without proprioception, so that the policy looks for its goal (docs/results.md).
    "demo": TrainConfig(
        size="small",
        state_dropout=0.5,
        k_draws=2,
        log_every=50,
        batch_size=64,
        max_steps=3000,
        lr=5e-4,
        min_lr=2e-5,
        warmup=200,
        ema=0.995,
        val_every=1000,
        ckpt_every=500,
        workers=1,
    ),
}


def override(cfg: Any, pairs: list[str], flag: str = "--set") -> Any:
    """The dataclass ``cfg`` with ``KEY=VALUE`` pairs (command-line ``flag``) applied, each
    value parsed as its field's type (tuples as comma lists, booleans as true/false/1/0); the
    new config checks its values as it is built."""
    kinds = {f.name: f for f in fields(cfg)}
    defaults = type(cfg)()
    values: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or key not in kinds:
            raise ValueError(f"{flag} {pair!r}: expected KEY=VALUE with KEY one of {sorted(kinds)}")
        default = getattr(defaults, key)
        kind = str(kinds[key].type)
        try:
            if "tuple" in kind:
                values[key] = tuple(x for x in raw.split(",") if x)
            elif isinstance(default, bool):
                if raw.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                values[key] = raw.lower() in ("true", "1")
            elif isinstance(default, int):
                values[key] = int(raw)
            elif isinstance(default, float):
                values[key] = float(raw)
            else:
                values[key] = raw
        except ValueError:
            raise ValueError(f"{flag} {pair!r}: {raw!r} is not a valid {kind}") from None
    return replace(cfg, **values)


def settings_help() -> str:
    """Every setting of :class:`TrainConfig` with its default, for ``abot train --help``."""
    rows = [f"  {f.name:<16} {getattr(_DEFAULTS, f.name)!r}" for f in fields(TrainConfig)]
    return "settings (--set KEY=VALUE; default shown):\n" + "\n".join(rows)
