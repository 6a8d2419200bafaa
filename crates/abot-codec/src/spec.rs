//! Action specs: what each value of a source's action and state vectors means.
//!
//! A spec is declarative (TOML or JSON) and is validated before use; a source whose vectors it
//! cannot describe completely is refused, never guessed. Example (a LIBERO-style arm whose
//! actions are base-frame position/rotation-vector deltas and whose state is the pose):
//!
//! ```toml
//! action_dim = 7
//! state_dim = 8
//! [[arms]]
//! side = "right"
//! action = { type = "delta", frame = "base", position = [0, 3], rotation = [3, 6], repr = "rotvec" }
//! state = { type = "pose", position = [0, 3], rotation = [3, 6], repr = "rotvec" }
//! gripper = { action = 6, state = 7, open = -1.0, closed = 1.0 }
//! ```

use crate::dual::Arm;
use crate::error::{CodecError, Result};
use abot_kinematics::{Chain, Frame, Repr, Urdf};
use serde::{Deserialize, Serialize};

/// A half-open index range `[start, end)` into a vector.
pub type Slice = [usize; 2];

/// The most values an action or state vector may have: far beyond any robot, and small enough
/// that validation's per-index bookkeeping is never a huge allocation.
pub const MAX_DIM: usize = 1 << 16;

/// What an arm's action values are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase", deny_unknown_fields)]
pub enum ActionKind {
    /// The end-effector pose to reach, in the base frame.
    Absolute {
        /// Position values (metres after `position_scale`).
        position: Slice,
        /// Rotation values; absent when the orientation is not commanded (kept as is).
        rotation: Option<Slice>,
        /// Representation of the rotation values.
        repr: Option<String>,
    },
    /// A pose change in `frame`.
    Delta {
        /// `"base"` or `"ee"`.
        frame: String,
        /// Position values.
        position: Slice,
        /// Rotation values; absent when the orientation is fixed (no rotation commanded).
        rotation: Option<Slice>,
        /// Representation of the rotation values.
        repr: Option<String>,
        /// Metres per action unit (e.g. 0.01 for MetaWorld).
        #[serde(default = "one")]
        position_scale: f64,
        /// Radians per action unit of a `rotvec` rotation (e.g. 0.5 for robosuite's OSC).
        #[serde(default = "one")]
        rotation_scale: f64,
    },
    /// Joint position targets of the state's chain (same order as the state's joints).
    Joints {
        /// Joint values.
        indices: Slice,
    },
}

/// What an arm's state values are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase", deny_unknown_fields)]
pub enum StateKind {
    /// The end-effector pose in the base frame.
    Pose {
        /// Position values (metres).
        position: Slice,
        /// Rotation values; absent for arms whose orientation is fixed (then `fixed_rotation`).
        rotation: Option<Slice>,
        /// Representation of the rotation values.
        repr: Option<String>,
        /// The constant orientation (rotation vector) of an arm whose state has no rotation.
        fixed_rotation: Option<[f64; 3]>,
    },
    /// Joint positions, turned into poses by forward kinematics.
    Joints {
        /// Joint values, in the chain's joint order.
        indices: Slice,
        /// The URDF file.
        urdf: String,
        /// Chain base link.
        base_link: String,
        /// Chain tip link.
        tip_link: String,
        /// Optional tool offset `[x, y, z, roll, pitch, yaw]` after the tip.
        tcp: Option<[f64; 6]>,
    },
}

/// The gripper of an arm: where it is and which raw values mean open and closed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperSpec {
    /// Index in the action vector.
    pub action: usize,
    /// Index in the state vector, if the state has one.
    pub state: Option<usize>,
    /// The raw value meaning fully open (unified 0).
    pub open: f64,
    /// The raw value meaning fully closed (unified 1).
    pub closed: f64,
    /// The state's raw value meaning fully open, where it differs from the action's (e.g. a
    /// finger opening in metres while the command is ±1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_open: Option<f64>,
    /// The state's raw value meaning fully closed, where it differs from the action's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_closed: Option<f64>,
}

impl GripperSpec {
    /// The state's open and closed values (the action's unless given).
    #[must_use]
    pub fn state_range(&self) -> (f64, f64) {
        (
            self.state_open.unwrap_or(self.open),
            self.state_closed.unwrap_or(self.closed),
        )
    }
}

/// One arm of a source.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    /// Which half of the unified vector it fills (single-arm sources: `"right"`).
    pub side: Arm,
    /// Its action values.
    pub action: ActionKind,
    /// Its state values.
    pub state: StateKind,
    /// Its gripper, if it has one.
    pub gripper: Option<GripperSpec>,
}

/// A source's action and state vectors, described completely.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    /// Length of the action vector.
    pub action_dim: usize,
    /// Length of the state vector.
    pub state_dim: usize,
    /// Action indices that carry nothing the unified space keeps (written as 0 by
    /// `from_unified`); every other index must belong to an arm.
    #[serde(default)]
    pub ignore: Vec<usize>,
    /// One or two arms.
    pub arms: Vec<ArmSpec>,
}

fn one() -> f64 {
    1.0
}

/// A validated spec with its rotation representations parsed and chains loaded.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The spec as given.
    pub spec: ActionSpec,
    /// Per arm.
    pub arms: Vec<ResolvedArm>,
}

/// An arm ready for conversion.
#[derive(Debug, Clone)]
pub struct ResolvedArm {
    /// Half of the unified vector.
    pub side: Arm,
    /// Action layout.
    pub action: ResolvedAction,
    /// State layout.
    pub state: ResolvedState,
    /// Gripper.
    pub gripper: Option<GripperSpec>,
}

/// Parsed action layout.
#[derive(Debug, Clone)]
pub enum ResolvedAction {
    /// Target pose in the base frame.
    Absolute {
        /// Position slice.
        position: Slice,
        /// Rotation slice and representation.
        rotation: Option<(Slice, Repr)>,
    },
    /// Pose change.
    Delta {
        /// Frame of the change.
        frame: Frame,
        /// Position slice.
        position: Slice,
        /// Rotation slice and representation.
        rotation: Option<(Slice, Repr)>,
        /// Metres per unit.
        position_scale: f64,
        /// Radians per unit (rotation vectors only).
        rotation_scale: f64,
    },
    /// Joint targets.
    Joints {
        /// Joint slice.
        indices: Slice,
    },
}

/// Parsed state layout.
#[derive(Debug, Clone)]
pub enum ResolvedState {
    /// Pose.
    Pose {
        /// Position slice.
        position: Slice,
        /// Rotation slice and representation, or the fixed orientation.
        rotation: Result<(Slice, Repr), [f64; 3]>,
    },
    /// Joints through FK.
    Joints {
        /// Joint slice.
        indices: Slice,
        /// The chain.
        chain: Box<Chain>,
    },
}

fn bad(message: impl Into<String>) -> CodecError {
    CodecError::Value {
        arg: "spec",
        message: message.into(),
    }
}

fn repr_of(arm: usize, part: &str, repr: Option<&String>, slice: Slice) -> Result<Repr> {
    let name = repr.ok_or_else(|| {
        bad(format!(
            "arms[{arm}].{part}: a rotation slice needs its repr"
        ))
    })?;
    let repr = Repr::parse(name).map_err(|e| bad(format!("arms[{arm}].{part}: {e}")))?;
    if slice[1] - slice[0] != repr.width() {
        return Err(bad(format!(
            "arms[{arm}].{part}.rotation {:?} has {} values but repr {name:?} needs {}",
            slice,
            slice[1] - slice[0],
            repr.width()
        )));
    }
    Ok(repr)
}

/// Claims an action's position (3 values) and optional rotation slices; returns the rotation
/// with its representation.
fn claim_pose(
    act: &mut [Option<String>],
    k: usize,
    position: Slice,
    rotation: Option<Slice>,
    repr: Option<&String>,
) -> Result<Option<(Slice, Repr)>> {
    claim(
        act,
        "action",
        position,
        format!("arms[{k}].action.position"),
    )?;
    if position[1] - position[0] != 3 {
        return Err(bad(format!(
            "arms[{k}].action.position needs 3 values, got {position:?}"
        )));
    }
    let Some(r) = rotation else { return Ok(None) };
    claim(act, "action", r, format!("arms[{k}].action.rotation"))?;
    Ok(Some((r, repr_of(k, "action", repr, r)?)))
}

/// Marks `slice` of the `what` vector as used by `name`, refusing overlaps and indices beyond
/// the vector.
#[allow(clippy::needless_pass_by_value)] // every caller builds the name just for this call
fn claim(used: &mut [Option<String>], what: &str, slice: Slice, name: String) -> Result<()> {
    let [a, b] = slice;
    if a >= b {
        return Err(bad(format!("{name}: slice {slice:?} is empty or reversed")));
    }
    if b > used.len() {
        return Err(bad(format!(
            "{name}: slice {slice:?} goes beyond the {what} vector of {} values",
            used.len()
        )));
    }
    for (i, slot) in used.iter_mut().enumerate().take(b).skip(a) {
        if let Some(other) = slot {
            return Err(bad(format!(
                "{name}: {what} index {i} is already used by {other}"
            )));
        }
        *slot = Some(name.clone());
    }
    Ok(())
}

impl ActionSpec {
    /// Parses TOML text.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        toml::from_str(text).map_err(|e| CodecError::File {
            path: origin.to_owned(),
            message: format!("invalid spec: {e}"),
        })
    }

    /// Parses JSON text.
    pub fn from_json(text: &str, origin: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| CodecError::File {
            path: origin.to_owned(),
            message: format!("invalid spec: {e}"),
        })
    }

    /// Reads a `.toml` or `.json` file.
    pub fn load(path: &std::path::Path) -> Result<Self> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| CodecError::File {
            path: name.clone(),
            message: format!("cannot read: {e}"),
        })?;
        match path.extension().and_then(|e| e.to_str()) {
            Some("toml") => Self::from_toml(&text, &name),
            Some("json") => Self::from_json(&text, &name),
            _ => Err(CodecError::File {
                path: name,
                message: "expected a .toml or .json file".into(),
            }),
        }
    }

    /// TOML text of the spec.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).map_err(|e| bad(e.to_string()))
    }

    /// JSON text of the spec.
    pub fn to_json(&self) -> Result<String> {
        serde_json::to_string_pretty(self).map_err(|e| bad(e.to_string()))
    }

    /// Checks the spec and loads what it refers to (URDFs).
    #[allow(clippy::too_many_lines)] // one check after the other, each with its own message
    pub fn resolve(&self) -> Result<Resolved> {
        if self.arms.is_empty() || self.arms.len() > 2 {
            return Err(bad(format!(
                "expected one or two arms, got {}",
                self.arms.len()
            )));
        }
        if self.arms.len() == 2 && self.arms[0].side == self.arms[1].side {
            return Err(bad(format!(
                "both arms are on the {:?} side",
                self.arms[0].side
            )));
        }
        for (what, dim) in [
            ("action_dim", self.action_dim),
            ("state_dim", self.state_dim),
        ] {
            if dim > MAX_DIM {
                return Err(bad(format!(
                    "{what} = {dim} is more values than any robot has (at most {MAX_DIM})"
                )));
            }
        }
        let mut act: Vec<Option<String>> = vec![None; self.action_dim];
        let mut st: Vec<Option<String>> = vec![None; self.state_dim];
        for (k, &i) in self.ignore.iter().enumerate() {
            if i >= self.action_dim {
                return Err(bad(format!(
                    "ignore[{k}] = {i} is beyond the action vector of {} values",
                    self.action_dim
                )));
            }
            claim(&mut act, "action", [i, i + 1], format!("ignore[{i}]"))?;
        }
        let mut arms = Vec::new();
        for (k, arm) in self.arms.iter().enumerate() {
            let action = match &arm.action {
                ActionKind::Absolute {
                    position,
                    rotation,
                    repr,
                } => {
                    let rotation = claim_pose(&mut act, k, *position, *rotation, repr.as_ref())?;
                    ResolvedAction::Absolute {
                        position: *position,
                        rotation,
                    }
                }
                ActionKind::Delta {
                    frame,
                    position,
                    rotation,
                    repr,
                    position_scale,
                    rotation_scale,
                } => {
                    for (name, v) in [
                        ("position_scale", position_scale),
                        ("rotation_scale", rotation_scale),
                    ] {
                        if !(v.is_finite() && *v > 0.0) {
                            return Err(bad(format!(
                                "arms[{k}].action.{name} must be positive, got {v}"
                            )));
                        }
                    }
                    let frame = Frame::parse("frame", frame)
                        .map_err(|e| bad(format!("arms[{k}].action.{e}")))?;
                    let rotation = claim_pose(&mut act, k, *position, *rotation, repr.as_ref())?;
                    // Scaling components is a rotation scale only for rotation vectors.
                    if (rotation_scale - 1.0).abs() > 0.0
                        && !matches!(rotation, Some((_, Repr::Rotvec)))
                    {
                        return Err(bad(format!(
                            "arms[{k}].action.rotation_scale needs a rotation with repr \"rotvec\""
                        )));
                    }
                    ResolvedAction::Delta {
                        frame,
                        position: *position,
                        rotation,
                        position_scale: *position_scale,
                        rotation_scale: *rotation_scale,
                    }
                }
                ActionKind::Joints { indices } => {
                    claim(
                        &mut act,
                        "action",
                        *indices,
                        format!("arms[{k}].action.indices"),
                    )?;
                    ResolvedAction::Joints { indices: *indices }
                }
            };
            let state = match &arm.state {
                StateKind::Pose {
                    position,
                    rotation,
                    repr,
                    fixed_rotation,
                } => {
                    claim(
                        &mut st,
                        "state",
                        *position,
                        format!("arms[{k}].state.position"),
                    )?;
                    if position[1] - position[0] != 3 {
                        return Err(bad(format!(
                            "arms[{k}].state.position needs 3 values, got {position:?}"
                        )));
                    }
                    let rotation = match (rotation, fixed_rotation) {
                        (Some(r), None) => {
                            claim(&mut st, "state", *r, format!("arms[{k}].state.rotation"))?;
                            Ok((*r, repr_of(k, "state", repr.as_ref(), *r)?))
                        }
                        (None, Some(f)) if f.iter().all(|v| v.is_finite()) => Err(*f),
                        (Some(_), Some(_)) => return Err(bad(format!("arms[{k}].state: give rotation or fixed_rotation, not both"))),
                        _ => {
                            return Err(bad(format!(
                                "arms[{k}].state: the orientation is unknown; give a rotation slice or the fixed_rotation (a finite rotation vector)"
                            )))
                        }
                    };
                    ResolvedState::Pose {
                        position: *position,
                        rotation,
                    }
                }
                StateKind::Joints {
                    indices,
                    urdf,
                    base_link,
                    tip_link,
                    tcp,
                } => {
                    claim(
                        &mut st,
                        "state",
                        *indices,
                        format!("arms[{k}].state.indices"),
                    )?;
                    let u = Urdf::from_file(std::path::Path::new(urdf))?;
                    let tcp = tcp.map(|t| ([t[0], t[1], t[2]], [t[3], t[4], t[5]]));
                    let chain = Chain::new(&u, base_link, tip_link, tcp)?;
                    if chain.dof() != indices[1] - indices[0] {
                        return Err(bad(format!(
                            "arms[{k}].state.indices {indices:?} has {} values but the chain {base_link} -> {tip_link} has {} joints",
                            indices[1] - indices[0],
                            chain.dof()
                        )));
                    }
                    ResolvedState::Joints {
                        indices: *indices,
                        chain: Box::new(chain),
                    }
                }
            };
            if let ResolvedAction::Joints { indices } = &action {
                let ResolvedState::Joints { indices: s, .. } = &state else {
                    return Err(bad(format!("arms[{k}]: joint actions need a joint state (its chain maps them to poses)")));
                };
                if indices[1] - indices[0] != s[1] - s[0] {
                    return Err(bad(format!("arms[{k}]: action.indices {indices:?} and state.indices {s:?} differ in length")));
                }
            }
            if let Some(g) = &arm.gripper {
                claim(
                    &mut act,
                    "action",
                    [g.action, g.action + 1],
                    format!("arms[{k}].gripper.action"),
                )?;
                if let Some(s) = g.state {
                    claim(
                        &mut st,
                        "state",
                        [s, s + 1],
                        format!("arms[{k}].gripper.state"),
                    )?;
                }
                let (so, sc) = g.state_range();
                for (what, open, closed) in [("open", g.open, g.closed), ("state_open", so, sc)] {
                    if !(open.is_finite() && closed.is_finite()) || (open - closed).abs() == 0.0 {
                        let other = if what == "open" {
                            "closed"
                        } else {
                            "state_closed"
                        };
                        return Err(bad(format!(
                            "arms[{k}].gripper: {what} ({open}) and {other} ({closed}) must be finite and differ"
                        )));
                    }
                }
            }
            arms.push(ResolvedArm {
                side: arm.side,
                action,
                state,
                gripper: arm.gripper.clone(),
            });
        }
        if let Some(i) = act.iter().position(Option::is_none) {
            return Err(bad(format!(
                "action index {i} is described by no arm; add it to an arm or to `ignore` (values are never guessed)"
            )));
        }
        Ok(Resolved {
            spec: self.clone(),
            arms,
        })
    }
}

/// What the spec fuzz target runs on each input: the first byte picks TOML (even) or JSON (odd)
/// for the rest. A spec that parses is validated, and a valid one must come back unchanged
/// through both formats. Specs that name a URDF are only parsed: resolving them would read
/// whatever path the input names. Public so the regular tests can replay the fuzz corpus.
#[doc(hidden)]
pub fn fuzz_one(data: &[u8]) {
    let [kind, rest @ ..] = data else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let parsed = if kind % 2 == 0 {
        ActionSpec::from_toml(text, "<fuzz>")
    } else {
        ActionSpec::from_json(text, "<fuzz>")
    };
    let Ok(spec) = parsed else {
        return;
    };
    let urdf = spec
        .arms
        .iter()
        .any(|a| matches!(a.state, StateKind::Joints { .. }));
    if urdf || spec.resolve().is_err() {
        return;
    }
    let json = spec.to_json().expect("a valid spec writes as JSON");
    assert_eq!(
        ActionSpec::from_json(&json, "<json>").ok(),
        Some(spec.clone())
    );
    let toml = spec.to_toml().expect("a valid spec writes as TOML");
    assert_eq!(ActionSpec::from_toml(&toml, "<toml>").ok(), Some(spec));
}
