//! URDF reading: the chains it builds, and the errors it gives for malformed documents.

use abot_kinematics::urdf::Pose;
use abot_kinematics::{Chain, KinError, Urdf};

const ARM: &str = r#"<?xml version="1.0"?>
<robot name="arm">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="tip"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="continuous">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0.2 0 0" rpy="0.3 0.2 0.1"/><axis xyz="0 1 1"/>
  </joint>
  <joint name="j3" type="prismatic">
    <parent link="l2"/><child link="tip"/>
    <origin xyz="0 0.1 0"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.5" effort="1" velocity="1"/>
  </joint>
  <transmission name="t"><joint name="j1"/></transmission>
</robot>"#;

fn urdf_error(xml: &str) -> String {
    match Urdf::parse(xml, "test.urdf").and_then(|u| Chain::new(&u, "base", "tip", None)) {
        Err(e @ KinError::Urdf { .. }) => e.to_string(),
        other => panic!("expected a URDF error, got {other:?}"),
    }
}

#[test]
fn reads_the_chain() {
    let u = Urdf::parse(ARM, "arm.urdf").unwrap();
    let c = Chain::new(&u, "base", "tip", None).unwrap();
    assert_eq!(c.joint_names, ["j1", "j2", "j3"]);
    assert_eq!(c.limits[0], (-2.0, 2.0));
    assert_eq!(c.limits[1], (f64::NEG_INFINITY, f64::INFINITY));
    // At q = 0 the tip is the composition of the joint origins.
    let t = c.fk_one(&[0.0, 0.0, 0.0]);
    let origins = u
        .joints
        .iter()
        .fold(Pose::IDENTITY, |acc, j| acc.then(&j.origin));
    for i in 0..3 {
        assert!((t.p[i] - origins.p[i]).abs() < 1e-15);
        for k in 0..3 {
            assert!((t.r[i][k] - origins.r[i][k]).abs() < 1e-15);
        }
    }
    // The prismatic joint moves the tip along its axis in the l2 frame by exactly q.
    let t1 = c.fk_one(&[0.0, 0.0, 0.25]);
    let moved: f64 = (0..3)
        .map(|i| (t1.p[i] - t.p[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!((moved - 0.25).abs() < 1e-15);
}

#[test]
fn errors_name_the_file_and_the_element() {
    let cases: &[(&str, &str)] = &[
        ("<robot><link", "not well-formed XML"),
        ("<notrobot/>", "root element must be <robot>"),
        (
            &ARM.replace(r#"type="continuous""#, r#"type="floating""#),
            "floating joints cannot be part",
        ),
        (
            &ARM.replace(r#"type="continuous""#, r#"type="planar""#),
            "planar joints cannot be part",
        ),
        (
            &ARM.replace(r#"type="continuous""#, r#"type="hinge""#),
            "unknown type \"hinge\"",
        ),
        (
            &ARM.replace(r#"xyz="0.2 0 0""#, r#"xyz="0.2 zero 0""#),
            "\"zero\" is not a number",
        ),
        (
            &ARM.replace(r#"xyz="0.2 0 0""#, r#"xyz="0.2 0""#),
            "expected 3 numbers, got 2",
        ),
        (
            &ARM.replace(r#"xyz="0.2 0 0""#, r#"xyz="0.2 0 nan""#),
            "values must be finite",
        ),
        (
            &ARM.replace(r#"<axis xyz="0 1 1"/>"#, r#"<axis xyz="0 0 0"/>"#),
            "<axis> is the zero vector",
        ),
        (
            &ARM.replace(r#"<parent link="l1"/>"#, r#"<parent link="nowhere"/>"#),
            "parent link \"nowhere\" is not defined",
        ),
        (
            &ARM.replace(r#"<child link="l2"/>"#, r#"<child link="l1"/>"#),
            "parent and child are the same link",
        ),
        (
            &ARM.replace(r#"<link name="l2"/>"#, r#"<link name="l1"/>"#),
            "duplicate link name",
        ),
        (
            &ARM.replace(
                r#"<limit lower="-2" upper="2" effort="1" velocity="1"/>"#,
                "",
            ),
            "need a <limit> element",
        ),
        (
            &ARM.replace(r#"lower="-2" upper="2""#, r#"lower="2" upper="-2""#),
            "lower 2 > upper -2",
        ),
        (
            &ARM.replace(r#"<child link="tip"/>"#, r#"<child link="l1"/>"#),
            "already the child",
        ),
    ];
    for (xml, needle) in cases {
        let msg = urdf_error(xml);
        assert!(msg.contains("test.urdf"), "{msg}");
        assert!(msg.contains(needle), "expected {needle:?} in {msg:?}");
    }
    // The element is named with its line.
    let msg = urdf_error(&ARM.replace(r#"type="continuous""#, r#"type="floating""#));
    assert!(msg.contains("joint \"j2\" (line 9)"), "{msg}");
}

#[test]
fn links_that_do_not_connect() {
    let u = Urdf::parse(ARM, "test.urdf").unwrap();
    let msg = Chain::new(&u, "tip", "base", None).unwrap_err().to_string();
    assert!(msg.contains("not connected to base_link \"tip\""), "{msg}");
    let msg = Chain::new(&u, "base", "nope", None)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("no such link"), "{msg}");
    let msg = Chain::new(&u, "l2", "l2", None).unwrap_err().to_string();
    assert!(msg.contains("no movable joint"), "{msg}");
    // A second root (a link no joint attaches) is refused, as urdfdom does.
    let xml = ARM.replace("</robot>", r#"<link name="loose"/></robot>"#);
    let msg = Urdf::parse(&xml, "test.urdf").unwrap_err().to_string();
    assert!(
        msg.contains("one root link; these have no parent: \"base\", \"loose\""),
        "{msg}"
    );
}

#[test]
fn a_cycle_is_refused() {
    let xml = r#"<robot name="c"><link name="r"/><link name="a"/><link name="b"/>
      <joint name="ra" type="fixed"><parent link="r"/><child link="z"/></joint>
      <joint name="ab" type="fixed"><parent link="a"/><child link="b"/></joint>
      <joint name="ba" type="fixed"><parent link="b"/><child link="a"/></joint></robot>"#
        .replace(r#"<child link="z"/>"#, r#"<child link="r"/>"#);
    let msg = Urdf::parse(&xml, "cycle.urdf").unwrap_err().to_string();
    assert!(msg.contains("cycle"), "{msg}");
    let two = r#"<robot name="c"><link name="a"/><link name="b"/>
      <joint name="ab" type="fixed"><parent link="a"/><child link="b"/></joint>
      <joint name="ba" type="fixed"><parent link="b"/><child link="a"/></joint></robot>"#;
    let msg = Urdf::parse(two, "cycle.urdf").unwrap_err().to_string();
    assert!(msg.contains("cycle"), "{msg}");
}

#[test]
fn origin_quaternions_and_axes_without_xyz() {
    // URDF 1.1 allows quat_xyzw instead of rpy; both must agree.
    let rpy = ARM.replace(r#"rpy="0.3 0.2 0.1""#, r#"rpy="0 0 1.5707963267948966""#);
    let quat = ARM.replace(
        r#"rpy="0.3 0.2 0.1""#,
        r#"quat_xyzw="0 0 0.7071067811865476 0.7071067811865476""#,
    );
    let (a, b) = (
        Urdf::parse(&rpy, "a").unwrap(),
        Urdf::parse(&quat, "b").unwrap(),
    );
    let (ca, cb) = (
        Chain::new(&a, "base", "tip", None).unwrap(),
        Chain::new(&b, "base", "tip", None).unwrap(),
    );
    let (ta, tb) = (ca.fk_one(&[0.4, -0.3, 0.1]), cb.fk_one(&[0.4, -0.3, 0.1]));
    for i in 0..3 {
        assert!((ta.p[i] - tb.p[i]).abs() < 1e-15);
    }
    let both = ARM.replace(r#"rpy="0.3 0.2 0.1""#, r#"rpy="0 0 1" quat_xyzw="0 0 0 1""#);
    assert!(urdf_error(&both).contains("not both"));
    let bad = ARM.replace(r#"rpy="0.3 0.2 0.1""#, r#"quat_xyzw="0 0 0 0""#);
    assert!(urdf_error(&bad).contains("zero-norm"));
    let no_xyz = ARM.replace(r#"<axis xyz="0 1 1"/>"#, "<axis/>");
    assert!(
        urdf_error(&no_xyz).contains("<axis> (line 11) has no xyz attribute"),
        "{}",
        urdf_error(&no_xyz)
    );
}

/// Every file of the fuzzing corpus parses or fails with an error; none may panic.
#[test]
fn fuzz_corpus_never_panics() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/urdf_parse");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let bytes = std::fs::read(entry.unwrap().path()).unwrap();
        abot_kinematics::urdf::fuzz_one(&bytes);
        seen += 1;
    }
    assert!(
        seen >= 5,
        "corpus at {} has only {seen} files",
        dir.display()
    );
}
