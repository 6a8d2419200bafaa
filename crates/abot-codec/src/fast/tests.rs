use super::*;

#[test]
fn byte_table_is_gpt2s() {
    let t = byte_level_chars();
    assert_eq!(t[usize::from(b'A')], 'A');
    assert_eq!(t[0], '\u{100}');
    assert_eq!(t[usize::from(b' ')], '\u{120}');
    assert_eq!(t[0xAD], '\u{143}');
    let distinct: std::collections::HashSet<char> = t.iter().copied().collect();
    assert_eq!(distinct.len(), 256);
}

fn lcg(state: &mut u64) -> u64 {
    *state = state
        .wrapping_mul(6_364_136_223_846_793_005)
        .wrapping_add(1_442_695_040_888_963_407);
    *state >> 33
}

/// The id → bytes table is what `tokenizers`' own ByteLevel decode does, lossy UTF-8
/// included, for single ids and for random sequences.
#[test]
fn piece_table_matches_the_crate_decoder() {
    let (t, d, n) = (8, 2, 200);
    let mut state = 7;
    let x: Vec<f64> = (0..n * t * d)
        .map(|_| (lcg(&mut state) % 2001) as f64 / 1000.0 - 1.0)
        .collect();
    let tok = FastTokenizer::fit(&x, t, d, 30.0, 400).unwrap();
    let lossy = |ids: &[u32]| {
        let bytes: Vec<u8> = ids
            .iter()
            .flat_map(|&id| tok.piece(i64::from(id)).unwrap().to_vec())
            .collect();
        String::from_utf8_lossy(&bytes).into_owned()
    };
    let size = tok.bpe_vocab_size() as u32;
    for id in 0..size {
        assert_eq!(
            lossy(&[id]),
            tok.bpe.decode(&[id], false).unwrap(),
            "id {id}"
        );
    }
    for _ in 0..500 {
        let len = (lcg(&mut state) % 12) as usize;
        let ids: Vec<u32> = (0..len).map(|_| lcg(&mut state) as u32 % size).collect();
        assert_eq!(lossy(&ids), tok.bpe.decode(&ids, false).unwrap(), "{ids:?}");
    }
}

#[test]
#[allow(clippy::float_cmp)] // exact values are the point
fn rounding_is_numpys() {
    for (v, r) in [
        (0.5, 0.0),
        (1.5, 2.0),
        (2.5, 2.0),
        (-0.5, -0.0),
        (-1.5, -2.0),
        (-2.5, -2.0),
        (0.499_999_999_999_999_94, 0.0),
        (4_503_599_627_370_495.5, 4_503_599_627_370_496.0),
        (1e300, 1e300),
        (-7.25, -7.0),
    ] {
        assert_eq!(round_half_even(v), r, "{v}");
        assert_eq!(round_half_even(v), v.round_ties_even(), "{v}");
    }
    let mut state = 3;
    for _ in 0..100_000 {
        let v = (lcg(&mut state) as f64 - 2_147_483_648.0) / 64.0;
        assert_eq!(
            round_half_even(v).to_bits(),
            v.round_ties_even().to_bits(),
            "{v}"
        );
    }
}

#[test]
fn dct_round_trips() {
    let dct = Dct::new(7);
    let x: Vec<f64> = (0..21).map(|i| (f64::from(i) * 0.37).sin()).collect();
    let mut c = vec![0.0; 21];
    let mut y = vec![0.0; 21];
    dct.forward(&x, 3, &mut c);
    dct.inverse(&c, 3, &mut y);
    for (a, b) in x.iter().zip(&y) {
        assert!((a - b).abs() < 1e-14);
    }
}
