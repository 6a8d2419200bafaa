//! Decodes arbitrary token ids with arbitrary T and D: never a panic, strict and relaxed agree.
//!
//! Input: byte 0 → T (1..=16), byte 1 → D (1..=8), byte 2 → number of chunks (1..=4), then
//! little-endian i16 ids dealt to the chunks in turn, so both vocabulary ids and negative or
//! oversized ones occur.

#![no_main]

use abot_codec::fast::FastTokenizer;
use abot_codec::CodecError;
use std::sync::LazyLock;

/// Small and fixed, so each run is fast and every crash replays: 100 chunks (8, 3) of smooth
/// motion, at a scale that makes two-byte characters (and so invalid UTF-8) possible.
static TOKENIZER: LazyLock<FastTokenizer> = LazyLock::new(|| {
    let (n, t, d) = (100, 8, 3);
    let x: Vec<f64> = (0..n * t * d)
        .map(|i| {
            let (c, s, j) = (i / (t * d), (i / d) % t, i % d);
            ((c as f64 * 0.37 + j as f64) * 1.3 + s as f64 * 0.2).sin()
        })
        .collect();
    FastTokenizer::fit(&x, t, d, 40.0, 512).expect("the fixed fuzz tokenizer fits")
});

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let [t, d, k, rest @ ..] = data else {
        return;
    };
    let (t, d, k) = (
        usize::from(t % 16) + 1,
        usize::from(d % 8) + 1,
        usize::from(k % 4) + 1,
    );
    let mut rows = vec![Vec::new(); k];
    for (i, pair) in rest.chunks_exact(2).enumerate() {
        rows[i % k].push(i64::from(i16::from_le_bytes([pair[0], pair[1]])));
    }
    let tok = &*TOKENIZER;
    let strict = tok.decode(&rows, t, d);
    let (relaxed, valid) = tok.decode_relaxed(&rows, t, d).expect("T, D ≥ 1");
    assert_eq!(relaxed.len(), k * t * d);
    assert!(relaxed.iter().all(|v| v.is_finite()));
    match strict {
        Ok(out) => {
            assert!(valid.iter().all(|&v| v));
            assert_eq!(out, relaxed);
        }
        Err(CodecError::Decode { chunk, .. }) => {
            assert!(!valid[chunk] && valid[..chunk].iter().all(|&v| v));
        }
        Err(e) => panic!("unexpected error {e}"),
    }
});
