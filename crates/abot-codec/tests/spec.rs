//! Spec parsing against bad text: the fuzz corpus replays without a panic, and the checks that
//! the fuzz target found missing give errors.

use abot_codec::ActionSpec;

#[test]
fn fuzz_corpus_never_panics() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/spec_parse");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        abot_codec::spec::fuzz_one(&std::fs::read(entry.unwrap().path()).unwrap());
        seen += 1;
    }
    assert!(
        seen >= 5,
        "corpus at {} has only {seen} files",
        dir.display()
    );
}

fn resolve_error(toml: &str) -> String {
    ActionSpec::from_toml(toml, "<test>")
        .unwrap()
        .resolve()
        .unwrap_err()
        .to_string()
}

const ARM: &str = r#"
[[arms]]
side = "right"
action = { type = "delta", frame = "ee", position = [0, 3] }
state = { type = "pose", position = [0, 3], fixed_rotation = [0.0, 0.0, 0.0] }
"#;

#[test]
fn huge_dims_are_refused_not_allocated() {
    let e = resolve_error(&format!(
        "action_dim = 1000000000000000000\nstate_dim = 3\n{ARM}"
    ));
    assert!(e.contains("action_dim = 1000000000000000000"), "{e}");
    let e = resolve_error(&format!("action_dim = 3\nstate_dim = 65537\n{ARM}"));
    assert!(e.contains("state_dim = 65537"), "{e}");
}

#[test]
fn ignored_index_beyond_the_vector_is_named() {
    let e = resolve_error(&format!(
        "action_dim = 4\nstate_dim = 3\nignore = [18446744073709551615]\n{ARM}"
    ));
    assert!(e.contains("ignore[0] = 18446744073709551615"), "{e}");
    assert!(e.contains("beyond the action vector of 4 values"), "{e}");
}
