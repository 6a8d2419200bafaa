"""Cleaning rules for converted episodes, each with a reason code, and the report they fill.

An episode is dropped when any rule fires; instructions may instead be *refined* (whitespace and
case normalised, or translated by a user's hook). Every decision is counted per dataset and
reason in a :class:`Report`. Thresholds live in :class:`CleaningConfig`, whose field comments
give the reason for each default.
"""

from __future__ import annotations

import json
import re
import unicodedata
from collections import Counter
from collections.abc import Callable, Hashable, Sequence
from dataclasses import asdict, dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from abot_core.codec import LEFT, POS, RIGHT, ROT

# Reason codes: episodes dropped.
EMPTY_INSTRUCTION = "empty_instruction"
GARBLED_INSTRUCTION = "garbled_instruction"
NON_ENGLISH = "non_english"
BLANK_FRAMES = "blank_frames"
MOTION_BLUR = "motion_blur"
ABNORMAL_LENGTH = "abnormal_length"
ACTION_JUMP = "action_jump"
TIMESTAMP_MISMATCH = "timestamp_mismatch"
# Non-finite or invalid rotation values in the source's actions or states.
INVALID_VALUES = "invalid_values"
# Reason codes: kept but changed.
INSTRUCTION_NORMALISED = "instruction_normalised"
TRANSLATED = "translated"
EXCLUDED_CAMERA = "excluded_camera"
SUBTASK_DROPPED = "subtask_dropped"
# A whole source is refused before anything is written (SourceError naming the source and one
# of these codes): its spec or columns leave the action semantics open; its root holds no
# LeRobot dataset; its files cannot be read as LeRobot v3.0.
AMBIGUOUS_SPEC = "ambiguous_spec"
MISSING_SOURCE = "missing_source"
UNREADABLE_SOURCE = "unreadable_source"

PLACEHOLDERS = frozenset(
    "none null nan n/a na task default todo tbd test unknown placeholder instruction "
    "no_instruction no-instruction empty dummy xxx".split()
) | {"default task", "no instruction", "do something", "lorem ipsum"}

Translate = Callable[[str], str | None]


@dataclass(frozen=True)
class CleaningConfig:
    """Thresholds of the cleaning rules (defaults documented with their reason)."""

    # Lowest English confidence (lingua, over the languages of `languages`) an instruction that
    # lingua does not call English may have. Measured here: MetaWorld-style task names such as
    # "peg insert side" score ≥ 0.12, while German/French/Spanish/Italian/Portuguese commands
    # scored ≤ 0.074; 0.1 sits between, erring towards keeping.
    min_english_confidence: float = 0.1
    languages: tuple[str, ...] = (
        *("ENGLISH", "CHINESE", "GERMAN", "FRENCH", "SPANISH", "ITALIAN"),
        *("JAPANESE", "KOREAN", "RUSSIAN", "PORTUGUESE", "DUTCH"),
    )
    # A frame is blank when its grey-level standard deviation is below this (0-255 scale): a
    # black, white or single-colour image; a textured scene is far above 10.
    blank_std: float = 3.0
    # Episodes whose sampled frames are blank more often than this are dropped: a camera that
    # fails for a tenth of the episode leaves the policy blind for a whole action chunk or more.
    max_blank_fraction: float = 0.1
    # Variance of the 4-neighbour Laplacian (0-255 grey levels) below which a frame counts as
    # motion-blurred. Measured on the fixtures' 64x64 block textures: ~6,600 sharp, ~50 after a
    # 7x7 box blur, ~5 after 15x15. 10 catches only heavy blur, so that smoothly shaded
    # simulator renders are not dropped; raise it for real camera images.
    min_sharpness: float = 10.0
    # Episodes with more than this share of blurred sampled frames are dropped.
    max_blur_fraction: float = 0.5
    # Frames sampled per episode and camera for the image rules, evenly spaced from the first
    # to the last (from a video, each is the nearest keyframe at or before its place, which
    # decodes alone): a blank stretch longer than a third of the episode always contains one.
    # Each costs a decode (4.6 ms for a 256x256 AV1 keyframe of textured content here), and
    # a conversion decodes no other frame: 8 took 1.8x as long on 2-camera video.
    frames_per_episode: int = 4
    # Robust z-score |0.6745 (L - median) / MAD| above which an episode length is abnormal
    # (Iglewicz & Hoaglin's outlier rule), among the episodes of its task; applied with at
    # least `min_episodes_for_length` episodes, since a median of fewer says little.
    max_length_z: float = 3.5
    min_episodes_for_length: int = 5
    # Smallest scale of that z-score, as a share of the median length: an episode within
    # 3.5 x 10 % = 35 % of its task's median is never abnormal. A scripted expert repeats
    # itself so closely that its MAD alone would drop an ordinary retry (door-open in 106
    # frames where the median is 90: z = 3.6 at a 5 % floor).
    min_length_scale: float = 0.1
    # Episodes shorter than this are dropped whatever the others: they hold no motion to learn.
    min_length: int = 5
    # Per-step end-effector motion (unified actions and consecutive unified states) above these
    # is a jump: far beyond what shipped controllers command in one step (LIBERO's OSC at most
    # 0.087 m and 0.87 rad, MetaWorld 0.017 m), so only glitches and teleports trip them.
    max_step_m: float = 0.2
    max_step_rad: float = 1.0
    # Largest relative deviation of a step between timestamps from 1/fps, and of a video
    # segment's duration from length/fps (in frames): more means dropped or duplicated frames,
    # so actions no longer line up with images.
    max_timestamp_error: float = 0.25
    max_video_error_frames: float = 1.5

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if isinstance(value, float | int) and not (np.isfinite(value) and value >= 0):
                raise ValueError(f"CleaningConfig.{name} must be finite and >= 0, got {value!r}")
        if self.frames_per_episode < 1:
            raise ValueError(
                f"CleaningConfig.frames_per_episode must be >= 1, got {self.frames_per_episode}"
            )


# --- instructions -----------------------------------------------------------------------------

_ESCAPES = re.compile(
    r"\\[nrtx0ub'\"]|\\x[0-9a-fA-F]{2}|\x1b\[|&#\d+;|&[a-z]{2,6};|%[0-9A-Fa-f]{2}|Ã[\x80-\xbf]|â€"
)
_REPEAT = re.compile(r"(.)\1{3,}")
_CONSONANTS = re.compile(r"[bcdfghjklmnpqrstvwxz]{6,}", re.IGNORECASE)


def normalise_instruction(text: str) -> str:
    """Whitespace collapsed, ends stripped of spaces and full stops, first letter lower case."""
    t = " ".join(text.split()).strip().rstrip(".").strip()
    return t[:1].lower() + t[1:] if t[:2] != t[:2].upper() else t


def garbled(text: str) -> str | None:
    """Why ``text`` looks garbled (escape sequences, control characters, nonsense runs), or
    None."""
    if any(unicodedata.category(c).startswith("C") for c in text):
        return "control or format characters"
    if m := _ESCAPES.search(text):
        return f"escape sequence {m.group()!r}"
    if m := _REPEAT.search(text):
        return f"repeated character run {m.group()!r}"
    if m := _CONSONANTS.search(text):
        return f"consonant run {m.group()!r}"
    if any(len(w) > 30 for w in text.split()):
        return "a word longer than 30 characters"
    letters = sum(c.isalpha() for c in text)
    if letters < 0.6 * sum(not c.isspace() for c in text):
        return "mostly non-letters"
    return None


@cache
def _detector(languages: tuple[str, ...]) -> Any:
    from lingua import Language, LanguageDetectorBuilder

    # Loaded lazily, the models come in as texts need them and cost more in all (2.4 s against
    # 1.4 s here for two short instructions); the converter loads them in a helper process.
    builder = LanguageDetectorBuilder.from_languages(*(getattr(Language, n) for n in languages))
    return builder.with_preloaded_language_models().build()


def is_english(text: str, cfg: CleaningConfig) -> bool:
    """Whether ``text`` reads as English: Latin script only, and lingua calls it English or
    gives English at least ``cfg.min_english_confidence``."""
    for c in text:
        if c.isalpha() and not unicodedata.name(c, "").startswith("LATIN"):
            return False
    from lingua import Language

    det = _detector(cfg.languages)
    if det.detect_language_of(text) == Language.ENGLISH:
        return True
    return bool(
        det.compute_language_confidence(text, Language.ENGLISH) >= cfg.min_english_confidence
    )


@dataclass(frozen=True)
class InstructionVerdict:
    """The cleaned instruction (None when dropped), why it was dropped, and how it was refined."""

    text: str | None
    dropped: tuple[str, ...] = ()
    refined: tuple[str, ...] = ()
    detail: str = ""


def check_instruction(
    text: str, cfg: CleaningConfig, translate: Translate | None = None
) -> InstructionVerdict:
    """Applies the instruction rules to one instruction.

    Args:
        text: the raw instruction.
        cfg: thresholds.
        translate: called on instructions that are not English; returns an English text or None.
            The default (None) drops and reports them.
    """
    refined: list[str] = []
    if (g := garbled(text)) is not None:
        return InstructionVerdict(None, (GARBLED_INSTRUCTION,), detail=g)
    t = normalise_instruction(text)
    if t != text:
        refined.append(INSTRUCTION_NORMALISED)
    if t.lower() in PLACEHOLDERS or not any(c.isalpha() for c in t):
        return InstructionVerdict(None, (EMPTY_INSTRUCTION,), detail=f"{text!r}")
    if not is_english(t, cfg):
        out = translate(t) if translate is not None else None
        if out is None:
            return InstructionVerdict(None, (NON_ENGLISH,), detail=f"{text!r}")
        again = check_instruction(out, cfg)
        if again.text is None or not is_english(again.text, cfg):
            return InstructionVerdict(None, (NON_ENGLISH,), detail=f"translation {out!r} rejected")
        return InstructionVerdict(again.text, (), (*refined, TRANSLATED))
    return InstructionVerdict(t, (), tuple(refined))


# --- frames -----------------------------------------------------------------------------------


def grey(image: np.ndarray) -> np.ndarray:
    """Grey levels (H, W) float64 of an (H, W, 3) or (H, W) uint8 image (ITU-R BT.601)."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 3:
        img = img[..., :3] @ np.array([0.299, 0.587, 0.114])
    return img


def sharpness(image: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian of the grey image (interior pixels); a 2-D array
    is taken as the grey image itself."""
    g = grey(image) if np.ndim(image) == 3 else np.asarray(image, dtype=np.float64)
    if min(g.shape) < 3:
        return 0.0
    lap = g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:] - 4 * g[1:-1, 1:-1]
    return float(lap.var())


def check_frames(frames: list[np.ndarray], cfg: CleaningConfig) -> tuple[str, str] | None:
    """(reason, detail) when sampled frames of one camera are too often blank or blurred."""
    if not frames:
        return None
    greys = [grey(f) for f in frames]
    stds = np.array([g.std() for g in greys])
    blank = stds < cfg.blank_std
    if blank.mean() > cfg.max_blank_fraction:
        return (
            BLANK_FRAMES,
            f"{blank.sum()} of {len(frames)} sampled frames blank (grey std < {cfg.blank_std})",
        )
    sharp = np.array([sharpness(g) for g, b in zip(greys, blank, strict=True) if not b])
    blurred = sharp < cfg.min_sharpness
    if len(sharp) and blurred.mean() > cfg.max_blur_fraction:
        return MOTION_BLUR, (
            f"{blurred.sum()} of {len(sharp)} sampled frames blurred "
            f"(Laplacian variance median {np.median(sharp):.1f} < {cfg.min_sharpness})"
        )
    return None


def sample_positions(length: int, cfg: CleaningConfig) -> np.ndarray:
    """Frame positions within an episode that the image rules look at (evenly spaced)."""
    n = min(length, cfg.frames_per_episode)
    return np.unique(np.linspace(0, length - 1, n).round().astype(np.int64))


# --- numbers ----------------------------------------------------------------------------------


def length_outliers(
    lengths: np.ndarray, cfg: CleaningConfig, tasks: Sequence[Hashable] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which episodes of one dataset have an abnormal length (robust z-score, or too short), the
    median each was judged against, and whether that median was its own task's.

    A multi-task dataset mixes tasks whose episodes differ in length by a factor of several, so
    with ``tasks`` (one key per episode) an episode is judged among its own task's episodes:
    against the whole dataset, the long tasks' ordinary episodes look abnormal. A task with
    fewer than ``min_episodes_for_length`` episodes is judged against the whole dataset.
    """
    lengths = np.asarray(lengths, dtype=np.float64)
    out = lengths < cfg.min_length
    median = np.full(len(lengths), np.median(lengths) if len(lengths) else np.nan)
    own_task = np.zeros(len(lengths), dtype=bool)
    keys = [None] * len(lengths) if tasks is None else list(tasks)
    if len(keys) != len(lengths):
        raise ValueError(f"tasks: {len(keys)} keys for {len(lengths)} episodes")
    groups: dict[Hashable, list[int]] = {}
    for i, key in enumerate(keys):
        groups.setdefault(key, []).append(i)
    # (members, the lengths they are judged against)
    judged = [(g, lengths[g]) for g in groups.values() if len(g) >= cfg.min_episodes_for_length]
    if tasks is not None:
        for g, _ in judged:
            own_task[g] = True
    small = [i for g in groups.values() if len(g) < cfg.min_episodes_for_length for i in g]
    if small and len(lengths) >= cfg.min_episodes_for_length:
        judged.append((small, lengths))
    for g, ref in judged:
        med = np.median(ref)
        mad = np.median(np.abs(ref - med))
        # With most lengths equal the MAD is 0; the mean absolute deviation then still
        # scales the few that differ (1.2533 makes it consistent for normal data, as 1.4826
        # does for the MAD). The floor (`min_length_scale` of the median, at least one
        # frame) keeps fixed-length datasets from dropping episodes a frame or two off.
        scale = mad / 0.6745 if mad > 0 else 1.2533 * np.mean(np.abs(ref - med))
        scale = max(scale, cfg.min_length_scale * med, 1.0)
        out[g] |= np.abs(lengths[g] - med) / scale > cfg.max_length_z
        median[g] = med
    return out, median, own_task


def jump(
    unified: np.ndarray, state: np.ndarray, mask: np.ndarray, cfg: CleaningConfig
) -> str | None:
    """Why an episode's unified actions (T, 14) or states (T, 14) jump, or None."""
    from abot_core.kinematics import delta_eef

    for arm, a in (("left", LEFT), ("right", RIGHT)):
        o, r = a + POS, a + ROT
        if not mask[o : o + 3].any():
            continue
        moved: np.ndarray = np.zeros((0, 6))
        if len(state) > 1:
            moved = delta_eef(state[:, o : o + 3], state[:, r : r + 3], repr="rotvec")
        checks = [
            (
                "action translation",
                np.linalg.norm(unified[:, o : o + 3], axis=1),
                cfg.max_step_m,
                "m",
            ),
            (
                "action rotation",
                np.linalg.norm(unified[:, r : r + 3], axis=1),
                cfg.max_step_rad,
                "rad",
            ),
            ("state translation", np.linalg.norm(moved[:, :3], axis=1), cfg.max_step_m, "m"),
            ("state rotation", np.linalg.norm(moved[:, 3:], axis=1), cfg.max_step_rad, "rad"),
        ]
        for what, size, limit, unit in checks:
            bad = np.flatnonzero(size > limit)
            if len(bad):
                i = bad[0]
                return f"{arm} {what} {size[i]:.3g} {unit} at step {i} (limit {limit} {unit})"
    return None


def timestamp_problem(
    timestamps: np.ndarray,
    fps: float,
    length: int,
    video_seconds: dict[str, float],
    cfg: CleaningConfig,
) -> str | None:
    """Why an episode's timestamps or video segments disagree with its fps, or None."""
    dt = np.diff(np.asarray(timestamps, dtype=np.float64))
    if len(dt):
        err = np.abs(dt * fps - 1.0)
        i = int(np.argmax(err))
        if err[i] > cfg.max_timestamp_error:
            return f"step {i} lasts {dt[i]:.4g} s, expected {1 / fps:.4g} s at {fps} fps"
    for key, seconds in video_seconds.items():
        off = abs(seconds * fps - length)
        if off > cfg.max_video_error_frames:
            return (
                f"video {key} lasts {seconds:.3f} s = {seconds * fps:.1f} frames for {length} rows"
            )
    return None


# --- report -----------------------------------------------------------------------------------


@dataclass
class _Counts:
    kept: int = 0
    dropped: int = 0
    frames_kept: int = 0
    frames_dropped: int = 0
    dropped_by: Counter[str] = field(default_factory=Counter)
    refined_by: Counter[str] = field(default_factory=Counter)


class Report:
    """Kept, dropped and refined episodes per dataset and reason, plus one record per episode."""

    def __init__(self) -> None:
        self._counts: dict[str, _Counts] = {}
        self.episodes: list[dict[str, Any]] = []

    def add(
        self,
        dataset: str,
        episode: int,
        frames: int,
        dropped: list[str],
        refined: list[str],
        details: list[str],
    ) -> None:
        """Records one episode's verdict."""
        c = self._counts.setdefault(dataset, _Counts())
        if dropped:
            c.dropped += 1
            c.frames_dropped += frames
        else:
            c.kept += 1
            c.frames_kept += frames
        c.dropped_by.update(set(dropped))
        c.refined_by.update(set(refined))
        self.episodes.append(
            {
                "dataset": dataset,
                "episode_index": episode,
                "frames": frames,
                "kept": not dropped,
                "dropped": sorted(set(dropped)),
                "refined": sorted(set(refined)),
                "details": details,
            }
        )

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-ready data."""
        return {
            "datasets": {
                name: {
                    "kept": c.kept,
                    "dropped": c.dropped,
                    "frames_kept": c.frames_kept,
                    "frames_dropped": c.frames_dropped,
                    "dropped_by": dict(sorted(c.dropped_by.items())),
                    "refined_by": dict(sorted(c.refined_by.items())),
                }
                for name, c in self._counts.items()
            },
            "episodes": self.episodes,
        }

    def save(self, path: Path) -> None:
        """Writes :meth:`to_dict` as JSON."""
        path.write_text(json.dumps(self.to_dict(), indent=1))

    def table(self) -> str:
        """A plain-text table: one row per dataset and outcome/reason."""
        rows = [("dataset", "outcome", "reason", "episodes")]
        for name, c in self._counts.items():
            rows.append((name, "kept", "", str(c.kept)))
            rows += [(name, "dropped", r, str(n)) for r, n in sorted(c.dropped_by.items())]
            rows += [(name, "refined", r, str(n)) for r, n in sorted(c.refined_by.items())]
        widths = [max(len(r[i]) for r in rows) for i in range(4)]
        return "\n".join(
            "  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows
        )
