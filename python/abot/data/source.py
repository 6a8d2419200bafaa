"""Sources: a LeRobot v3.0 root plus what its columns mean.

A source names its dataset and embodiment, the action and state columns, the cameras to keep
(mapped to UniACT camera names) and its instruction fields, and carries an
:class:`abot_core.codec.ActionSpec` for the action and state vectors. Presets live in
``presets/*.toml``; a user's source file may start from one (``preset = "libero"``) and
override any field.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from abot.data.lerobot_io import read_info
from abot_core.codec import ActionSpec

PRESETS_DIR = Path(__file__).parent / "presets"
# The explicit registry of shipped presets (name → file); `template` documents every field.
PRESETS: dict[str, Path] = {
    name: PRESETS_DIR / f"{name}.toml"
    for name in ("libero", "aloha", "metaworld", "aloha_ee", "template")
}

_SOURCE_KEYS = {"embodiment", "action", "state", "cameras", "exclude_cameras", "subtasks"}


class SourceError(ValueError):
    """A source that cannot be converted without guessing (the message says what is wrong)."""


@dataclass(frozen=True)
class Source:
    """One dataset to convert.

    Attributes:
        name: dataset name in the UniACT output (and the statistics group).
        root: the LeRobot v3.0 dataset root; never written to.
        embodiment: embodiment name (robot and action semantics), shared across datasets.
        spec: what each action and state value means.
        action_key: the native action column.
        state_key: the native state column.
        cameras: source image key → UniACT camera name, for the views kept.
        exclude_cameras: image keys dropped on purpose (reported, not an error).
        subtasks: optional JSONL file (relative to root) of subtask annotations, one object per
            line: ``{"episode_index", "start", "end", "instruction"}`` with frames
            ``[start, end)`` of that episode.
    """

    name: str
    root: Path
    embodiment: str
    spec: ActionSpec
    action_key: str = "action"
    state_key: str = "observation.state"
    cameras: Mapping[str, str] = field(default_factory=dict)
    exclude_cameras: tuple[str, ...] = ()
    subtasks: str | None = None

    def __post_init__(self) -> None:
        for attr in ("name", "embodiment", "action_key", "state_key"):
            value = getattr(self, attr)
            if not isinstance(value, str) or not value.strip():
                raise SourceError(
                    f"source {self.name!r}: {attr} must be a non-empty string, got {value!r}"
                )
        names = list(self.cameras.values())
        dup = next((n for n in names if names.count(n) > 1), None)
        if dup is not None:
            raise SourceError(f"source {self.name!r}: two cameras map to UniACT camera {dup!r}")
        both = set(self.cameras) & set(self.exclude_cameras)
        if both:
            raise SourceError(
                f"source {self.name!r}: cameras {sorted(both)} are both kept and excluded"
            )

    @staticmethod
    def from_preset(preset: str, root: str | Path, name: str | None = None) -> Source:
        """The source at ``root`` described by a shipped preset (``PRESETS``)."""
        if preset not in PRESETS:
            raise SourceError(f"unknown preset {preset!r}; presets: {', '.join(sorted(PRESETS))}")
        return _build({"preset": preset, "root": str(root), "name": name}, Path.cwd())

    @staticmethod
    def load(path: str | Path) -> Source:
        """A source file (TOML): ``root``, optional ``name`` and ``preset``, a ``[source]`` table
        and a ``[spec]`` table; relative paths are relative to the file."""
        path = Path(path)
        try:
            doc = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise SourceError(f"{path}: unreadable source file ({e})") from e
        return _build(doc, path.parent)

    def check(self) -> dict[str, Any]:
        """Checks the source against its dataset's features; returns the dataset's info.json.

        Raises:
            SourceError: missing columns, widths that disagree with the spec, or camera keys that
                are not image features.
            DatasetFormatError: the root is not a LeRobot v3.0 dataset.
        """
        info = read_info(self.root)
        feats = info.get("features", {})
        for key, want in (
            (self.action_key, self.spec.action_dim),
            (self.state_key, self.spec.state_dim),
        ):
            if key not in feats:
                raise SourceError(
                    f"source {self.name!r}: no column {key!r} in {self.root}; "
                    f"columns: {sorted(feats)}"
                )
            shape = list(feats[key].get("shape", []))
            if shape != [want]:
                raise SourceError(
                    f"source {self.name!r}: column {key!r} has shape {shape}, "
                    f"the spec describes {want} values"
                )
        # Excluding a view the dataset does not have is harmless; keeping one is not.
        for key in [*self.cameras, *(k for k in self.exclude_cameras if k in feats)]:
            dtype = feats.get(key, {}).get("dtype")
            if dtype not in ("image", "video"):
                raise SourceError(
                    f"source {self.name!r}: camera {key!r} is not an image feature of {self.root}"
                )
        images = {k for k, f in feats.items() if f.get("dtype") in ("image", "video")}
        unsaid = images - set(self.cameras) - set(self.exclude_cameras)
        if unsaid:
            raise SourceError(
                f"source {self.name!r}: cameras {sorted(unsaid)} are neither kept nor excluded; "
                "list each under `cameras` or `exclude_cameras`"
            )
        if self.subtasks is not None and not (self.root / self.subtasks).is_file():
            raise SourceError(
                f"source {self.name!r}: subtask file {self.root / self.subtasks} not found"
            )
        return info


def parse_source(arg: str) -> Source:
    """``PRESET:ROOT`` (e.g. ``libero:/data/libero_10``) or the path of a source file."""
    preset, sep, root = arg.partition(":")
    if sep and preset in PRESETS:
        return Source.from_preset(preset, root)
    path = Path(arg)
    if path.suffix == ".toml" and path.is_file():
        return Source.load(path)
    raise SourceError(
        f"source {arg!r}: expected PRESET:ROOT with a preset in {sorted(PRESETS)} "
        "or a source .toml file"
    )


def _read_preset(name: str) -> dict[str, Any]:
    return tomllib.loads(PRESETS[name].read_text())


def _build(doc: dict[str, Any], base: Path) -> Source:
    unknown = set(doc) - {"preset", "root", "name", "source", "spec"}
    if unknown:
        raise SourceError(f"unknown source fields {sorted(unknown)}")
    preset = doc.get("preset")
    merged: dict[str, Any] = {"source": {}, "spec": None}
    spec_base = base
    if preset is not None:
        if preset not in PRESETS:
            raise SourceError(f"unknown preset {preset!r}; presets: {', '.join(sorted(PRESETS))}")
        p = _read_preset(preset)
        merged["source"].update(p.get("source", {}))
        merged["spec"] = p.get("spec")
        spec_base = PRESETS_DIR
    merged["source"].update(doc.get("source", {}))
    if doc.get("spec") is not None:
        merged["spec"], spec_base = doc["spec"], base
    if doc.get("root") is None:
        raise SourceError("a source needs `root`, the LeRobot dataset folder")
    root = (base / doc["root"]).resolve()
    name = doc.get("name") or root.name
    src = merged["source"]
    unknown = set(src) - _SOURCE_KEYS
    if unknown:
        raise SourceError(f"source {name!r}: unknown [source] fields {sorted(unknown)}")
    if merged["spec"] is None:
        raise SourceError(
            f"source {name!r}: no [spec]; the meaning of its actions is never guessed"
        )
    try:
        spec = ActionSpec.from_dict(_resolve_urdfs(merged["spec"], spec_base))
    except ValueError as e:
        raise SourceError(f"source {name!r}: ambiguous or invalid action spec: {e}") from e
    if "embodiment" not in src:
        raise SourceError(f"source {name!r}: [source] needs `embodiment`")
    return Source(
        name=name,
        root=root,
        embodiment=src["embodiment"],
        spec=spec,
        action_key=src.get("action", "action"),
        state_key=src.get("state", "observation.state"),
        cameras=dict(src.get("cameras", {})),
        exclude_cameras=tuple(src.get("exclude_cameras", ())),
        subtasks=src.get("subtasks"),
    )


def _resolve_urdfs(spec: dict[str, Any], base: Path) -> dict[str, Any]:
    """The spec with relative URDF paths made relative to the file that names them."""
    out = dict(spec)
    arms = []
    for arm in spec.get("arms", []):
        arm = dict(arm)
        state = arm.get("state")
        if isinstance(state, dict) and isinstance(state.get("urdf"), str):
            state = dict(state)
            state["urdf"] = str((base / state["urdf"]).resolve())
            arm["state"] = state
        arms.append(arm)
    out["arms"] = arms
    return out
