//! A URDF reader for kinematic chains: links, joints, origins, axes and limits.
//!
//! Only what forward kinematics needs is read; visuals, inertias and transmissions are ignored.
//! Every error names the document and the element (with its line).

use crate::error::{KinError, Result};
use crate::rotation::{euler_to_quat, norm3, quat_to_matrix, EulerSeq, Mat3, Vec3};
use std::collections::HashMap;

/// A rigid transform `x ↦ r·x + p`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation (row-major).
    pub r: Mat3,
    /// Translation (metres).
    pub p: Vec3,
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Self = Self {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        p: [0.0; 3],
    };

    /// A transform from a URDF `xyz` and `rpy` (rpy = scipy's extrinsic `'xyz'`).
    #[must_use]
    pub fn from_xyz_rpy(xyz: Vec3, rpy: Vec3) -> Self {
        let seq = EulerSeq {
            axes: [0, 1, 2],
            extrinsic: true,
        };
        Self {
            r: quat_to_matrix(euler_to_quat(rpy, seq)),
            p: xyz,
        }
    }

    /// `self ∘ other`: apply `other` first.
    #[must_use]
    pub fn then(&self, other: &Self) -> Self {
        Self {
            r: mat_mul(&self.r, &other.r),
            p: crate::rotation::add3(mat_vec(&self.r, other.p), self.p),
        }
    }
}

pub(crate) fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| {
        std::array::from_fn(|j| a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j])
    })
}

pub(crate) fn mat_vec(a: &Mat3, v: Vec3) -> Vec3 {
    std::array::from_fn(|i| a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2])
}

/// URDF joint types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis, within limits.
    Revolute,
    /// Rotation about the axis, unbounded (one angle).
    Continuous,
    /// Translation along the axis.
    Prismatic,
    /// No motion.
    Fixed,
    /// Six degrees of freedom (refused on a chain).
    Floating,
    /// Planar motion (refused on a chain).
    Planar,
}

/// One `<joint>` element.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// `name` attribute.
    pub name: String,
    /// `type` attribute.
    pub kind: JointKind,
    /// `<parent link>`.
    pub parent: String,
    /// `<child link>`.
    pub child: String,
    /// `<origin>`: the child frame in the parent frame at zero joint value.
    pub origin: Pose,
    /// `<axis>`, normalised (default x), in the joint frame.
    pub axis: Vec3,
    /// `<limit lower upper>` (revolute and prismatic only).
    pub limit: Option<(f64, f64)>,
    /// Whether a `<mimic>` element couples this joint to another.
    pub mimic: bool,
    /// Line of the element in the document, for error messages.
    pub line: u32,
}

/// A parsed URDF document.
#[derive(Debug, Clone, PartialEq)]
pub struct Urdf {
    /// Where the document came from (a path, or `<string>`), for error messages.
    pub source_name: String,
    /// Link names in document order.
    pub links: Vec<String>,
    /// Joints in document order.
    pub joints: Vec<Joint>,
}

struct Ctx<'a> {
    source: &'a str,
    doc: &'a roxmltree::Document<'a>,
}

impl Ctx<'_> {
    fn line(&self, node: roxmltree::Node<'_, '_>) -> u32 {
        self.doc.text_pos_at(node.range().start).row
    }

    fn err(&self, element: impl Into<String>, message: impl Into<String>) -> KinError {
        KinError::Urdf {
            source_name: self.source.to_owned(),
            element: element.into(),
            message: message.into(),
        }
    }

    fn vec3(
        &self,
        node: roxmltree::Node<'_, '_>,
        attr: &str,
        default: Vec3,
        owner: &str,
    ) -> Result<Vec3> {
        let Some(text) = node.attribute(attr) else {
            return Ok(default);
        };
        let where_ = format!(
            "{owner} <{}> (line {})",
            node.tag_name().name(),
            self.line(node)
        );
        let mut out = [0.0; 3];
        let mut count = 0;
        for word in text.split_whitespace() {
            let v: f64 = word.parse().map_err(|_| {
                self.err(
                    &where_,
                    format!("{attr}=\"{text}\": {word:?} is not a number"),
                )
            })?;
            if !v.is_finite() {
                return Err(self.err(&where_, format!("{attr}=\"{text}\": values must be finite")));
            }
            if count < 3 {
                out[count] = v;
            }
            count += 1;
        }
        if count != 3 {
            return Err(self.err(
                &where_,
                format!("{attr}=\"{text}\": expected 3 numbers, got {count}"),
            ));
        }
        Ok(out)
    }

    fn number(
        &self,
        node: roxmltree::Node<'_, '_>,
        attr: &str,
        owner: &str,
    ) -> Result<Option<f64>> {
        let Some(text) = node.attribute(attr) else {
            return Ok(None);
        };
        let where_ = format!(
            "{owner} <{}> (line {})",
            node.tag_name().name(),
            self.line(node)
        );
        let v: f64 = text
            .trim()
            .parse()
            .map_err(|_| self.err(&where_, format!("{attr}=\"{text}\" is not a number")))?;
        if v.is_nan() {
            return Err(self.err(&where_, format!("{attr} is NaN")));
        }
        Ok(Some(v))
    }

    /// `<origin xyz rpy>` or, as URDF 1.1 allows, `<origin xyz quat_xyzw>`.
    fn origin(&self, o: roxmltree::Node<'_, '_>, owner: &str) -> Result<Pose> {
        let xyz = self.vec3(o, "xyz", [0.0; 3], owner)?;
        let Some(text) = o.attribute("quat_xyzw") else {
            return Ok(Pose::from_xyz_rpy(
                xyz,
                self.vec3(o, "rpy", [0.0; 3], owner)?,
            ));
        };
        let here = format!("{owner} <origin> (line {})", self.line(o));
        if o.attribute("rpy").is_some() {
            return Err(self.err(&here, "give rpy or quat_xyzw, not both"));
        }
        let words: Vec<&str> = text.split_whitespace().collect();
        let q: Vec<f64> = words.iter().filter_map(|w| w.parse().ok()).collect();
        if words.len() != 4 || q.len() != 4 {
            return Err(self.err(&here, format!("quat_xyzw=\"{text}\": expected 4 numbers")));
        }
        let q = crate::rotation::quat_normalize([q[0], q[1], q[2], q[3]])
            .map_err(|f| self.err(&here, format!("quat_xyzw=\"{text}\": {f}")))?;
        Ok(Pose {
            r: quat_to_matrix(q),
            p: xyz,
        })
    }

    fn joint(&self, node: roxmltree::Node<'_, '_>) -> Result<Joint> {
        let line = self.line(node);
        let name = node
            .attribute("name")
            .ok_or_else(|| self.err(format!("<joint> (line {line})"), "missing name attribute"))?
            .to_owned();
        let owner = format!("joint {name:?}");
        let here = format!("{owner} (line {line})");
        let kind = match node.attribute("type") {
            Some("revolute") => JointKind::Revolute,
            Some("continuous") => JointKind::Continuous,
            Some("prismatic") => JointKind::Prismatic,
            Some("fixed") => JointKind::Fixed,
            Some("floating") => JointKind::Floating,
            Some("planar") => JointKind::Planar,
            Some(other) => {
                return Err(self.err(
                    &here,
                    format!("unknown type {other:?}; expected revolute, continuous, prismatic, fixed, floating or planar"),
                ))
            }
            None => return Err(self.err(&here, "missing type attribute")),
        };
        let child_el = |tag: &str| node.children().find(|c| c.has_tag_name(tag));
        let link_of = |tag: &str| -> Result<String> {
            let el =
                child_el(tag).ok_or_else(|| self.err(&here, format!("missing <{tag}> element")))?;
            el.attribute("link").map(str::to_owned).ok_or_else(|| {
                self.err(
                    &here,
                    format!("<{tag}> (line {}) has no link attribute", self.line(el)),
                )
            })
        };
        let parent = link_of("parent")?;
        let child = link_of("child")?;
        let origin = match child_el("origin") {
            Some(o) => self.origin(o, &owner)?,
            None => Pose::IDENTITY,
        };
        let mut axis = match child_el("axis") {
            Some(a) if a.attribute("xyz").is_none() => {
                return Err(self.err(
                    &here,
                    format!("<axis> (line {}) has no xyz attribute", self.line(a)),
                ));
            }
            Some(a) => self.vec3(a, "xyz", [1.0, 0.0, 0.0], &owner)?,
            None => [1.0, 0.0, 0.0],
        };
        if matches!(
            kind,
            JointKind::Revolute | JointKind::Continuous | JointKind::Prismatic
        ) {
            let n = norm3(axis);
            if n == 0.0 {
                return Err(self.err(&here, "<axis> is the zero vector"));
            }
            axis = axis.map(|x| x / n);
        }
        let limit = if matches!(kind, JointKind::Revolute | JointKind::Prismatic) {
            let el = child_el("limit").ok_or_else(|| {
                self.err(
                    &here,
                    "revolute and prismatic joints need a <limit> element (as urdfdom requires)",
                )
            })?;
            let lower = self.number(el, "lower", &owner)?.unwrap_or(0.0);
            let upper = self.number(el, "upper", &owner)?.unwrap_or(0.0);
            if lower > upper {
                return Err(self.err(&here, format!("<limit> lower {lower} > upper {upper}")));
            }
            Some((lower, upper))
        } else {
            None
        };
        Ok(Joint {
            name,
            kind,
            parent,
            child,
            origin,
            axis,
            limit,
            mimic: child_el("mimic").is_some(),
            line,
        })
    }
}

impl Urdf {
    /// Reads a URDF file.
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| KinError::Urdf {
            source_name: name.clone(),
            element: "file".into(),
            message: format!("cannot read: {e}"),
        })?;
        Self::parse(&text, &name)
    }

    /// Parses URDF text; `source_name` names it in errors.
    pub fn parse(xml: &str, source_name: &str) -> Result<Self> {
        let doc = roxmltree::Document::parse(xml).map_err(|e| KinError::Urdf {
            source_name: source_name.to_owned(),
            element: "document".into(),
            message: format!("not well-formed XML: {e}"),
        })?;
        let ctx = Ctx {
            source: source_name,
            doc: &doc,
        };
        let root = doc.root_element();
        if !root.has_tag_name("robot") {
            return Err(ctx.err(
                format!("<{}> (line {})", root.tag_name().name(), ctx.line(root)),
                "the root element must be <robot>",
            ));
        }
        let mut links = Vec::new();
        let mut link_line = HashMap::new();
        let mut joints: Vec<Joint> = Vec::new();
        for el in root.children().filter(roxmltree::Node::is_element) {
            match el.tag_name().name() {
                "link" => {
                    let line = ctx.line(el);
                    let name = el.attribute("name").ok_or_else(|| {
                        ctx.err(format!("<link> (line {line})"), "missing name attribute")
                    })?;
                    if let Some(first) = link_line.insert(name.to_owned(), line) {
                        return Err(ctx.err(
                            format!("link {name:?} (line {line})"),
                            format!("duplicate link name (first defined on line {first})"),
                        ));
                    }
                    links.push(name.to_owned());
                }
                "joint" => joints.push(ctx.joint(el)?),
                _ => {}
            }
        }
        check_tree(&ctx, &links, &link_line, &joints)?;
        Ok(Self {
            source_name: source_name.to_owned(),
            links,
            joints,
        })
    }
}

/// What the fuzz target runs on each input: parse, then build chains between some link pairs
/// and evaluate them. Public so the regular tests can replay the fuzz corpus.
#[doc(hidden)]
pub fn fuzz_one(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(urdf) = Urdf::parse(text, "<fuzz>") else {
        return;
    };
    let links = &urdf.links;
    for base in links.iter().take(4) {
        for tip in links.iter().rev().take(4) {
            if let Ok(chain) = crate::Chain::new(&urdf, base, tip, None) {
                let q = vec![0.5; chain.dof()];
                let _ = chain.fk(&q, 1);
            }
        }
    }
}

/// urdfdom's structural rules: joint names unique, links defined, one parent per link, one root
/// link, no cycles.
fn check_tree(
    ctx: &Ctx<'_>,
    links: &[String],
    link_line: &HashMap<String, u32>,
    joints: &[Joint],
) -> Result<()> {
    let mut joint_line: HashMap<&str, u32> = HashMap::new();
    let mut parent_of: HashMap<&str, &Joint> = HashMap::new();
    for j in joints {
        let here = format!("joint {:?} (line {})", j.name, j.line);
        if let Some(first) = joint_line.insert(&j.name, j.line) {
            return Err(ctx.err(
                here,
                format!("duplicate joint name (first defined on line {first})"),
            ));
        }
        for (role, link) in [("parent", &j.parent), ("child", &j.child)] {
            if !link_line.contains_key(link.as_str()) {
                return Err(ctx.err(here, format!("{role} link {link:?} is not defined")));
            }
        }
        if j.parent == j.child {
            return Err(ctx.err(here, "parent and child are the same link"));
        }
        if let Some(other) = parent_of.insert(&j.child, j) {
            return Err(ctx.err(
                here,
                format!(
                    "link {:?} is already the child of joint {:?}; a URDF must be a tree",
                    j.child, other.name
                ),
            ));
        }
    }
    // urdfdom's rules: one root link, and no cycles (each link reaches the root).
    let roots: Vec<&String> = links
        .iter()
        .filter(|l| !parent_of.contains_key(l.as_str()))
        .collect();
    if roots.len() != 1 && !links.is_empty() {
        let names = roots
            .iter()
            .map(|l| format!("{l:?}"))
            .collect::<Vec<_>>()
            .join(", ");
        let message = if roots.is_empty() {
            "every link has a parent: the joints form a cycle".to_owned()
        } else {
            format!("a URDF has one root link; these have no parent: {names}")
        };
        return Err(ctx.err("robot", message));
    }
    for start in links {
        let (mut link, mut steps) = (start.as_str(), 0);
        while let Some(j) = parent_of.get(link) {
            steps += 1;
            if steps > joints.len() {
                return Err(ctx.err(
                    format!("link {start:?}"),
                    "the joints above this link form a cycle",
                ));
            }
            link = &j.parent;
        }
    }
    Ok(())
}
