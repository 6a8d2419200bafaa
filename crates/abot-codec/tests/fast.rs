//! FAST tokenizer: round trips, strict and relaxed decoding, files, and bad input. The
//! cross-check against the reference processor is in tests/test_fast.py (it needs Python).

use abot_codec::fast::{FastTokenizer, DEFAULT_SCALE, DEFAULT_VOCAB_SIZE};
use abot_codec::CodecError;
use proptest::prelude::*;
use std::path::PathBuf;
use std::sync::LazyLock;

/// A deterministic stream in [0, 1) (PCG-style LCG): the tests need no rand crate.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Smooth motion on D − 1 dims and a gripper step on the last, in about [−1, 1]; (n, t, d).
fn trajectories(n: usize, t: usize, d: usize, seed: u64) -> Vec<f64> {
    let mut rng = Lcg(seed);
    let mut out = vec![0.0; n * t * d];
    for c in 0..n {
        let params: Vec<(f64, f64, f64, f64)> = (0..d)
            .map(|_| {
                (
                    rng.next() * 1.2 - 0.6,
                    0.3 + rng.next() * 2.0,
                    rng.next() * std::f64::consts::TAU,
                    rng.next() * 0.6 - 0.3,
                )
            })
            .collect();
        let switch = (rng.next() * 2.0 * t as f64) as usize;
        let open = rng.next() < 0.5;
        for i in 0..t {
            let s = i as f64 / t as f64;
            for (j, &(amp, freq, phase, off)) in params.iter().enumerate() {
                out[(c * t + i) * d + j] = if j + 1 == d {
                    if (i < switch) == open {
                        -1.0
                    } else {
                        1.0
                    }
                } else {
                    off + amp * (std::f64::consts::TAU * freq * s + phase).sin()
                };
            }
        }
    }
    out
}

const T: usize = 16;
const D: usize = 4;
const WIDE_SCALE: f64 = 100.0;

/// Fitted with constant ±1 chunks among the data: every coefficient of a chunk in [−1, 1] is at
/// most √T in size, which those chunks reach, so any such chunk lies in the fitted range. The
/// range (2·√16·100 = 800 ≥ 323) also puts every byte-level character in the initial alphabet,
/// so every code point in it can be spelled.
static WIDE: LazyLock<FastTokenizer> = LazyLock::new(|| {
    let mut x = trajectories(300, T, D, 1);
    x.extend(std::iter::repeat_n(1.0, T * D));
    x.extend(std::iter::repeat_n(-1.0, T * D));
    FastTokenizer::fit(&x, T, D, WIDE_SCALE, DEFAULT_VOCAB_SIZE).unwrap()
});

static SMALL: LazyLock<FastTokenizer> = LazyLock::new(|| {
    FastTokenizer::fit(&trajectories(200, 10, 3, 2), 10, 3, DEFAULT_SCALE, 256).unwrap()
});

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("abot-fast-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn to_i64(ids: &[Vec<u32>]) -> Vec<Vec<i64>> {
    ids.iter()
        .map(|r| r.iter().map(|&v| i64::from(v)).collect())
        .collect()
}

/// Per dim, ‖x − y‖₂ over time ≤ √T / (2·scale): each coefficient is off by at most half a
/// step and the transform is orthonormal.
fn assert_within_quantisation(x: &[f64], y: &[f64], t: usize, d: usize, scale: f64) {
    let bound = (t as f64).sqrt() / (2.0 * scale) + 1e-12;
    for (c, (xc, yc)) in x.chunks(t * d).zip(y.chunks(t * d)).enumerate() {
        for j in 0..d {
            let e: f64 = (0..t)
                .map(|i| (xc[i * d + j] - yc[i * d + j]).powi(2))
                .sum();
            assert!(
                e.sqrt() <= bound,
                "chunk {c} dim {j}: {} > {bound}",
                e.sqrt()
            );
        }
    }
}

#[test]
fn fit_records_its_parameters() {
    let tok = &*WIDE;
    assert_eq!(tok.scale().to_bits(), WIDE_SCALE.to_bits());
    assert_eq!(tok.vocab_size(), DEFAULT_VOCAB_SIZE);
    assert_eq!(tok.time_horizon(), Some(T));
    assert_eq!(tok.action_dim(), Some(D));
    assert_eq!(tok.min_token(), -400);
    assert!(tok.bpe_vocab_size() <= DEFAULT_VOCAB_SIZE + 1);
}

#[test]
fn round_trip_is_within_quantisation_error() {
    let x = trajectories(100, T, D, 3);
    let ids = WIDE.encode(&x, T, D).unwrap();
    assert_eq!(ids.len(), 100);
    // BPE compresses smooth motion: fewer ids than coefficients.
    let total: usize = ids.iter().map(Vec::len).sum();
    assert!(total < 100 * T * D, "{total}");
    let y = WIDE.decode(&to_i64(&ids), T, D).unwrap();
    assert_within_quantisation(&x, &y, T, D, WIDE_SCALE);
}

#[test]
fn encoding_is_deterministic_and_batch_independent() {
    let x = trajectories(80, T, D, 4);
    let batch = WIDE.encode(&x, T, D).unwrap();
    for (c, ids) in batch.iter().enumerate() {
        let one = WIDE.encode(&x[c * T * D..(c + 1) * T * D], T, D).unwrap();
        assert_eq!(&one[0], ids);
    }
    abot_kinematics::parallel::set_parallelism(false);
    let serial = WIDE.encode(&x, T, D);
    abot_kinematics::parallel::set_parallelism(true);
    assert_eq!(serial.unwrap(), batch);
}

#[test]
fn fitting_twice_gives_the_same_tokenizer() {
    let x = trajectories(150, 10, 3, 2);
    let a = FastTokenizer::fit(&x, 10, 3, DEFAULT_SCALE, 256).unwrap();
    let b = FastTokenizer::fit(&x, 10, 3, DEFAULT_SCALE, 256).unwrap();
    assert_eq!(a.tokenizer_json().unwrap(), b.tokenizer_json().unwrap());
}

#[test]
fn strict_decode_names_chunk_and_fault() {
    let x = trajectories(3, 10, 3, 5);
    let good = to_i64(&SMALL.encode(&x, 10, 3).unwrap());
    let n = SMALL.bpe_vocab_size() as i64;
    let fault = |rows: Vec<Vec<i64>>| match SMALL.decode(&rows, 10, 3) {
        Err(CodecError::Decode { chunk, message }) => (chunk, message),
        other => panic!("expected a decode error, got {other:?}"),
    };

    let mut rows = good.clone();
    rows[1][0] = -3;
    let (chunk, msg) = fault(rows);
    assert_eq!(chunk, 1);
    assert!(msg.contains("id -3") && msg.contains("negative"), "{msg}");

    let mut rows = good.clone();
    rows[2].push(n + 5);
    let (chunk, msg) = fault(rows);
    assert_eq!(chunk, 2);
    assert!(msg.contains("outside the vocabulary"), "{msg}");

    let mut rows = good.clone();
    rows[0].pop();
    let (chunk, msg) = fault(rows);
    assert_eq!(chunk, 0);
    assert!(msg.contains("expected T·D = 10·3 = 30"), "{msg}");

    // Wrong T and D with the right product is not detectable; a wrong product is.
    let err = SMALL.decode(&good, 10, 4).unwrap_err();
    assert!(err.to_string().contains("tokens[0]"), "{err}");
}

/// An id whose bytes are a lone UTF-8 continuation byte, if the vocabulary has one.
fn continuation_id(tok: &FastTokenizer, ids: &[Vec<u32>]) -> Option<i64> {
    // The tail of a two-byte coefficient is learned as its own token in any chunk with a
    // coefficient ≥ 128; look for the shortest id sequence that fails alone.
    ids.iter()
        .flatten()
        .map(|&v| i64::from(v))
        .find(|&id| match tok.decode(&[vec![id]], 1, 1) {
            Err(CodecError::Decode { message, .. }) => message.contains("UTF-8"),
            _ => false,
        })
}

#[test]
fn strict_decode_rejects_invalid_utf8() {
    let x = trajectories(200, T, D, 6);
    let ids = WIDE.encode(&x, T, D).unwrap();
    let id = continuation_id(&WIDE, &ids).expect("a token ending inside a character");
    let mut row = to_i64(&ids[..1]);
    row[0].insert(0, id);
    let err = WIDE.decode(&row, T, D).unwrap_err();
    assert!(err.to_string().contains("not valid UTF-8"), "{err}");
    let (_, valid) = WIDE.decode_relaxed(&row, T, D).unwrap();
    assert_eq!(valid, vec![false]);
}

#[test]
fn relaxed_decode_repairs_and_flags() {
    let x = trajectories(4, 10, 3, 7);
    let good = to_i64(&SMALL.encode(&x, 10, 3).unwrap());
    let strict = SMALL.decode(&good, 10, 3).unwrap();
    let mut rows = good.clone();
    let half = rows[1].len() / 2;
    rows[1].truncate(half);
    rows[2].push(-1);
    rows[3].extend_from_slice(&good[3]);
    let (out, valid) = SMALL.decode_relaxed(&rows, 10, 3).unwrap();
    assert_eq!(valid, vec![true, false, false, false]);
    assert_eq!(out.len(), 4 * 30);
    assert_eq!(out[..30], strict[..30]);
    // An unknown id is skipped, so the rest decodes as before.
    assert_eq!(out[60..90], strict[60..90]);
    // Doubled tokens: truncated to T·D, i.e. the first copy.
    assert_eq!(out[90..], strict[90..]);
    let (empty, valid) = SMALL.decode_relaxed(&[Vec::<i64>::new()], 10, 3).unwrap();
    assert_eq!(valid, vec![false]);
    assert!(empty.iter().all(|&v| v == 0.0));
}

#[test]
fn save_and_load_round_trip() {
    let dir = temp_dir("roundtrip");
    SMALL.save(&dir).unwrap();
    for f in [
        "processor_config.json",
        "tokenizer.json",
        "tokenizer_config.json",
        "special_tokens_map.json",
    ] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    let back = FastTokenizer::load(&dir).unwrap();
    assert_eq!(
        back.tokenizer_json().unwrap(),
        SMALL.tokenizer_json().unwrap()
    );
    assert_eq!(back.min_token(), SMALL.min_token());
    assert_eq!(back.time_horizon(), Some(10));
    let x = trajectories(20, 10, 3, 8);
    assert_eq!(
        back.encode(&x, 10, 3).unwrap(),
        SMALL.encode(&x, 10, 3).unwrap()
    );

    // transformers ≥ 5 keeps the tokenizer files in bpe_tokenizer/.
    let v5 = temp_dir("v5");
    std::fs::create_dir_all(v5.join("bpe_tokenizer")).unwrap();
    std::fs::copy(
        dir.join("processor_config.json"),
        v5.join("processor_config.json"),
    )
    .unwrap();
    std::fs::copy(
        dir.join("tokenizer.json"),
        v5.join("bpe_tokenizer/tokenizer.json"),
    )
    .unwrap();
    assert_eq!(
        FastTokenizer::load(&v5).unwrap().tokenizer_json().unwrap(),
        SMALL.tokenizer_json().unwrap()
    );
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&v5);
}

#[test]
fn bad_files_name_the_file() {
    let dir = temp_dir("bad");
    let file_of = |e: CodecError| match e {
        CodecError::File { path, message } => (path, message),
        other => panic!("expected a file error, got {other:?}"),
    };
    let (path, _) = file_of(FastTokenizer::load(&dir).unwrap_err());
    assert!(path.ends_with("processor_config.json"), "{path}");

    SMALL.save(&dir).unwrap();
    let config = dir.join("processor_config.json");
    let original = std::fs::read_to_string(&config).unwrap();
    std::fs::write(&config, "{ not json").unwrap();
    let (path, msg) = file_of(FastTokenizer::load(&dir).unwrap_err());
    assert!(
        path.ends_with("processor_config.json") && msg.contains("JSON"),
        "{msg}"
    );
    std::fs::write(&config, original.replace("\"min_token\"", "\"min_tok\"")).unwrap();
    let (_, msg) = file_of(FastTokenizer::load(&dir).unwrap_err());
    assert!(msg.contains("min_token"), "{msg}");
    std::fs::write(
        &config,
        original.replace("\"scale\": 10.0", "\"scale\": -1"),
    )
    .unwrap();
    let (_, msg) = file_of(FastTokenizer::load(&dir).unwrap_err());
    assert!(msg.contains("scale"), "{msg}");
    std::fs::write(&config, &original).unwrap();

    let tok = dir.join("tokenizer.json");
    std::fs::write(&tok, "[1, 2").unwrap();
    let (path, _) = file_of(FastTokenizer::load(&dir).unwrap_err());
    assert!(path.ends_with("tokenizer.json"), "{path}");
    std::fs::remove_file(&tok).unwrap();
    let (path, _) = file_of(FastTokenizer::load(&dir).unwrap_err());
    assert!(path.ends_with("tokenizer.json"), "{path}");
    SMALL.save(&dir).unwrap();
    let mut json: serde_json::Value =
        serde_json::from_str(&SMALL.tokenizer_json().unwrap()).unwrap();
    json["pre_tokenizer"] = serde_json::json!({ "type": "Whitespace" });
    std::fs::write(&tok, json.to_string()).unwrap();
    let (path, msg) = file_of(FastTokenizer::load(&dir).unwrap_err());
    assert!(
        path.ends_with("tokenizer.json") && msg.contains("ByteLevel"),
        "{path}: {msg}"
    );
    SMALL.save(&dir).unwrap();
    std::fs::write(dir.join("special_tokens_map.json"), "nope").unwrap();
    let (path, _) = file_of(FastTokenizer::load(&dir).unwrap_err());
    assert!(path.ends_with("special_tokens_map.json"), "{path}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_an_error() {
    let x = trajectories(5, 10, 3, 9);
    let msg = |e: CodecError| e.to_string();
    let mut nan = x.clone();
    nan[2 * 30 + 4] = f64::NAN;
    let m = msg(SMALL.encode(&nan, 10, 3).unwrap_err());
    assert!(
        m.contains("chunk 2") && m.contains("(1, 1)") && m.contains("NaN"),
        "{m}"
    );
    let m = msg(FastTokenizer::fit(&nan, 10, 3, 10.0, 256).unwrap_err());
    assert!(m.contains("chunk 2"), "{m}");
    let mut inf = x.clone();
    inf[0] = f64::INFINITY;
    assert!(msg(SMALL.encode(&inf, 10, 3).unwrap_err()).contains("inf"));
    assert!(msg(SMALL.encode(&x, 0, 3).unwrap_err()).contains("at least 1"));
    assert!(msg(SMALL.encode(&x, 7, 3).unwrap_err()).contains("do not split"));
    assert!(msg(FastTokenizer::fit(&[], 10, 3, 10.0, 256).unwrap_err()).contains("at least one"));
    assert!(msg(FastTokenizer::fit(&x, 10, 3, 0.0, 256).unwrap_err()).contains("scale"));
    assert!(msg(FastTokenizer::fit(&x, 10, 3, f64::NAN, 256).unwrap_err()).contains("scale"));
    assert!(msg(FastTokenizer::fit(&x, 10, 3, 10.0, 0).unwrap_err()).contains("vocab_size"));
    let m = msg(FastTokenizer::fit(&x, 10, 3, 1000.0, 256).unwrap_err());
    assert!(m.contains("range") && m.contains("vocab_size = 256"), "{m}");
    // Huge values: the coefficient is named instead of overflowing or panicking.
    let mut huge = x.clone();
    huge[0] = 1e300;
    assert!(msg(SMALL.encode(&huge, 10, 3).unwrap_err()).contains("too large"));
    huge[0] = 1e5;
    let m = msg(SMALL.encode(&huge, 10, 3).unwrap_err());
    assert!(m.contains("chunk 0"), "{m}");
    assert!(SMALL.decode(&[vec![1_i64]], 0, 3).is_err());
    assert!(SMALL.decode(&[vec![1_i64]], usize::MAX, 3).is_err());
    assert_eq!(SMALL.encode(&[], 10, 3).unwrap(), Vec::<Vec<u32>>::new());
    assert!(SMALL
        .decode(&Vec::<Vec<i64>>::new(), 10, 3)
        .unwrap()
        .is_empty());
}

/// Values below the fitted range clamp to its lowest character, as in the reference.
#[test]
fn coefficients_below_the_range_clamp() {
    let x = vec![-1.0; 10 * 3];
    let ids = SMALL.encode(&x, 10, 3).unwrap();
    let y = SMALL.decode(&to_i64(&ids), 10, 3).unwrap();
    let dc = y
        .iter()
        .take(3)
        .map(|v| v * (10f64).sqrt())
        .collect::<Vec<_>>();
    assert!(
        dc.iter()
            .all(|&v| v >= SMALL.min_token() as f64 / 10.0 - 1e-9),
        "{dc:?}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// Any chunk in [−1, 1] survives encode → decode within the quantisation bound.
    #[test]
    fn round_trip_any_chunk(x in prop::collection::vec(-1.0f64..=1.0, T * D)) {
        let ids = WIDE.encode(&x, T, D).unwrap();
        let y = WIDE.decode(&to_i64(&ids), T, D).unwrap();
        assert_within_quantisation(&x, &y, T, D, WIDE_SCALE);
    }

    /// Arbitrary ids with arbitrary T and D never panic; relaxed agrees with strict wherever
    /// strict succeeds, and always returns N·T·D values.
    #[test]
    fn decode_never_panics(
        rows in prop::collection::vec(
            prop::collection::vec(prop_oneof![0i64..300, any::<i64>()], 0..40), 0..4),
        t in 1usize..12,
        d in 1usize..5,
    ) {
        let strict = SMALL.decode(&rows, t, d);
        let (relaxed, valid) = SMALL.decode_relaxed(&rows, t, d).unwrap();
        prop_assert_eq!(relaxed.len(), rows.len() * t * d);
        prop_assert!(relaxed.iter().all(|v| v.is_finite()));
        match strict {
            Ok(out) => {
                prop_assert!(valid.iter().all(|&v| v));
                prop_assert_eq!(out, relaxed);
            }
            Err(CodecError::Decode { chunk, .. }) => {
                prop_assert!(!valid[chunk]);
                prop_assert!(valid[..chunk].iter().all(|&v| v));
            }
            Err(e) => prop_assert!(false, "unexpected error {e:?}"),
        }
    }
}
