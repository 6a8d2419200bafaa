//! The unified layout (UniACT): `[left arm | right arm]`, each arm `[x, y, z, rx, ry, rz, g]` —
//! position (a delta in actions), rotation vector, gripper. Single-arm data fills the right arm.

/// Values per arm.
pub const ARM_DIM: usize = 7;
/// Values of a unified action or state.
pub const UNIFIED_DIM: usize = 2 * ARM_DIM;
/// Offset of the left arm's values.
pub const LEFT: usize = 0;
/// Offset of the right arm's values (where single-arm data goes).
pub const RIGHT: usize = ARM_DIM;
/// Offset of the position (3 values) within an arm.
pub const POS: usize = 0;
/// Offset of the rotation vector (3 values) within an arm.
pub const ROT: usize = 3;
/// Offset of the gripper value within an arm.
pub const GRIPPER: usize = 6;
