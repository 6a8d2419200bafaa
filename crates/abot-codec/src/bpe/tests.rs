//! Everything here is checked against the `tokenizers` crate itself: the split against its
//! ByteLevel pre-tokenizer, the trainer against its BpeTrainer (the saved files must be
//! identical) and the encoder against its encode, on random texts built to hit every
//! branch of the GPT-2 pattern.
use super::pretokenize::{class_of, Class};
use super::*;
use tokenizers::models::bpe::{BpeTrainer, BPE};
use tokenizers::models::TrainerWrapper;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::{OffsetReferential, OffsetType, PreTokenizedString, PreTokenizer, Tokenizer};

fn lcg(state: &mut u64) -> u64 {
    *state = state
        .wrapping_mul(6_364_136_223_846_793_005)
        .wrapping_add(1_442_695_040_888_963_407);
    *state >> 33
}

/// Code points that exercise the pattern: contractions, spaces before each class, runs of
/// mixed whitespace (Unicode ones too), digits, letters, marks, symbols, controls.
const SPECIAL: &[u32] = &[
    0x27, 0x27, 0x27, 0x20, 0x20, 0x20, 0x73, 0x74, 0x6D, 0x64, 0x72, 0x65, 0x76, 0x6C, 0x9, 0xA,
    0xB, 0xC, 0xD, 0x85, 0xA0, 0x1680, 0x2000, 0x2028, 0x3000, 0x30, 0x39, 0xB2, 0xBC, 0x41, 0xAA,
    0xB5, 0x300, 0x2B, 0x0, 0x7F, 0x661, 0x16EE,
];

fn random_text(state: &mut u64, len: usize, top: u32) -> Vec<u32> {
    (0..len)
        .map(|_| {
            if lcg(state).is_multiple_of(3) {
                SPECIAL[lcg(state) as usize % SPECIAL.len()]
            } else {
                // Mostly a narrow band, as the rounded coefficients of one data set are.
                let c = (lcg(state) % u64::from(top)) as u32;
                if (0xD800..0xE000).contains(&c) {
                    0x20
                } else {
                    c
                }
            }
        })
        .collect()
}

fn as_string(cps: &[u32]) -> String {
    cps.iter().filter_map(|&c| char::from_u32(c)).collect()
}

#[test]
fn split_matches_the_crate() {
    let pre = ByteLevel::new(false, true, true);
    let mut state = 11;
    for round in 0..3000 {
        let top = [0x80, 0x800, 0x3400, 0x1_0000][round % 4];
        let cps = random_text(&mut state, 1 + round % 60, top);
        let s = as_string(&cps);
        let mut pts = PreTokenizedString::from(s.as_str());
        pre.pre_tokenize(&mut pts).unwrap();
        let theirs: Vec<(usize, usize)> = pts
            .get_splits(OffsetReferential::Original, OffsetType::Char)
            .into_iter()
            .map(|(_, o, _)| o)
            .collect();
        let mut ours = Vec::new();
        split(&cps, |a, b| ours.push((a, b)));
        assert_eq!(ours, theirs, "{s:?}");
    }
}

#[test]
fn classes_match_oniguruma_one_by_one() {
    // The table is built from runs over the whole plane; check single characters too.
    let l = SysRegex::new(r"^\p{L}$").unwrap();
    let n = SysRegex::new(r"^\p{N}$").unwrap();
    let sp = SysRegex::new(r"^\s$").unwrap();
    for cp in (0..0x3000).chain([0x1_0400, 0x1_D7CE, 0x2_0000, 0x1_F600]) {
        let Some(ch) = char::from_u32(cp) else {
            continue;
        };
        let s = ch.to_string();
        let hit = |re: &SysRegex| re.find_iter(&s).next().is_some();
        let expect = if hit(&l) {
            Class::Letter
        } else if hit(&n) {
            Class::Number
        } else if hit(&sp) {
            Class::Space
        } else {
            Class::Other
        };
        assert_eq!(class_of(cp), expect, "U+{cp:04X}");
    }
}

fn crate_fit(texts: &[String], alphabet: u32, vocab_size: usize) -> Tokenizer {
    let trainer = BpeTrainer::builder()
        .vocab_size(vocab_size)
        .min_frequency(2)
        .show_progress(false)
        .special_tokens(vec![])
        .initial_alphabet((0..alphabet).filter_map(char::from_u32).collect())
        .max_token_length(Some(10_000))
        .build();
    let mut tok = Tokenizer::new(BPE::default());
    tok.with_pre_tokenizer(Some(ByteLevel::new(false, true, true)));
    tok.train(&mut TrainerWrapper::BpeTrainer(trainer), texts.iter())
        .unwrap();
    tok
}

fn model_json(tok: &Tokenizer) -> serde_json::Value {
    serde_json::to_value(tok.get_model()).unwrap()
}

/// (vocab, merges) of our trainer in the crate's serialised form.
fn ours_as_crate(t: &Trained) -> (serde_json::Value, Vec<(String, String)>) {
    let vocab: serde_json::Map<String, serde_json::Value> = t
        .vocab
        .iter()
        .enumerate()
        .map(|(i, s)| (s.clone(), i.into()))
        .collect();
    // The crate keeps one rank per pair, the last.
    let mut last: HashMap<(u32, u32), usize> = HashMap::new();
    for (r, &p) in t.merges.iter().enumerate() {
        last.insert(p, r);
    }
    let mut merges: Vec<_> = last.into_iter().collect();
    merges.sort_by_key(|&(_, r)| r);
    let merges = merges
        .into_iter()
        .map(|((a, b), _)| (t.vocab[a as usize].clone(), t.vocab[b as usize].clone()))
        .collect();
    (serde_json::Value::Object(vocab), merges)
}

fn merges_of(tok: &Tokenizer) -> Vec<(String, String)> {
    model_json(tok)["merges"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m[0].as_str().unwrap().to_owned(),
                m[1].as_str().unwrap().to_owned(),
            )
        })
        .collect()
}

/// Texts shaped like FAST's: one band of code points with long runs of the "zero".
fn corpus(state: &mut u64, n: usize, len: usize, band: u32, zero: u32) -> Vec<Vec<u32>> {
    (0..n)
        .map(|_| {
            (0..len)
                .map(|i| {
                    if i > len / 4 && !lcg(state).is_multiple_of(4) {
                        zero
                    } else {
                        (lcg(state) % u64::from(band)) as u32
                    }
                })
                .collect()
        })
        .collect()
}

#[test]
fn trainer_and_encoder_match_the_crate() {
    let mut state = 5;
    // (texts, length, band of code points, "zero" code point, vocab size)
    for (n, len, band, zero, vocab) in [
        (300, 40, 60, 30, 300),
        (400, 98, 230, 110, 1024),
        (200, 64, 400, 200, 600),
        (150, 30, 2100, 1000, 2500),
        (50, 20, 40, 20, 40),
    ] {
        let texts = corpus(&mut state, n, len, band, zero);
        let strings: Vec<String> = texts.iter().map(|t| as_string(t)).collect();
        let theirs = crate_fit(&strings, band, vocab);
        let trained = train(texts.iter().map(Vec::as_slice), band, vocab, 2, 10_000);
        let (our_vocab, our_merges) = ours_as_crate(&trained);
        assert_eq!(
            model_json(&theirs)["vocab"],
            our_vocab,
            "vocab, band {band}"
        );
        assert_eq!(merges_of(&theirs), our_merges, "merges, band {band}");

        let encoder = Encoder::new(&theirs.get_vocab(false), &merges_of(&theirs), false).unwrap();
        assert!(encoder.back.is_some(), "band {band}");
        let fresh = corpus(&mut state, 100, len, band, zero);
        let mut scratch = Scratch::default();
        for encoder in [&encoder, &heap_only(&encoder)] {
            for t in texts.iter().take(100).chain(&fresh) {
                let expect = theirs.encode_fast(as_string(t).as_str(), false).unwrap();
                let mut ids = Vec::new();
                encoder.encode(t, &mut scratch, &mut ids).unwrap();
                assert_eq!(ids, expect.get_ids(), "band {band}");
            }
        }
    }
}

/// The same merges, always through the crate's heap.
fn heap_only(encoder: &Encoder) -> Encoder {
    Encoder {
        back: None,
        ..encoder.clone()
    }
}

/// Tokens, merges in rank order, and the code points to write texts with.
type HandMade<'a> = (&'a [&'a str], &'a [(&'a str, &'a str)], &'a [u32]);

/// Texts of a few symbols in long runs: many equal pairs, of which BPE merges the leftmost.
fn runs_text(state: &mut u64, alphabet: &[u32]) -> Vec<u32> {
    let mut t = Vec::new();
    for _ in 0..=lcg(state) % 30 {
        let c = alphabet[lcg(state) as usize % alphabet.len()];
        let n = 1 + lcg(state) as usize % [3, 40, 200][lcg(state) as usize % 3];
        t.extend(std::iter::repeat_n(c, n));
    }
    t
}

#[test]
fn runs_merge_as_the_crate_does() {
    let mut state = 21;
    // Trained merges, with words of one letter class and words broken by punctuation.
    for (alphabet, vocab) in [(&[0x61u32, 0x62, 0x63][..], 80), (&[0x57, 0x58, 0x5B], 300)] {
        let texts: Vec<Vec<u32>> = (0..300).map(|_| runs_text(&mut state, alphabet)).collect();
        let strings: Vec<String> = texts.iter().map(|t| as_string(t)).collect();
        let tok = crate_fit(&strings, 0x80, vocab);
        let encoder = Encoder::new(&tok.get_vocab(false), &merges_of(&tok), false).unwrap();
        assert!(encoder.monotone && encoder.back.is_some());
        let heap = heap_only(&encoder);
        let mut scratch = Scratch::default();
        for _ in 0..500 {
            let t = runs_text(&mut state, alphabet);
            let expect = tok.encode_fast(as_string(&t).as_str(), false).unwrap();
            for encoder in [&encoder, &heap] {
                let mut ids = Vec::new();
                encoder.encode(&t, &mut scratch, &mut ids).unwrap();
                assert_eq!(ids, expect.get_ids(), "{:?}", as_string(&t));
            }
        }
    }
    // Hand-made monotone merges: one token made from two different pairs (which the
    // backtracking encoder leaves to the heap); a merge that puts a symbol next to a run of
    // the same symbol on either side; and the `bpe` crate's example of a text whose
    // longest tokens are wrong — `abab` is `ab ab`, `ababc` is `ab a bc`.
    let sets: [(HandMade, bool); 3] = [
        (
            (
                &[
                    "a", "b", "aa", "aaa", "aaaa", "ab", "baa", "aaaab", "aaab", "bb",
                ],
                &[
                    ("a", "a"),
                    ("b", "b"),
                    ("a", "b"),
                    ("aa", "a"),
                    ("a", "aa"),
                    ("b", "aa"),
                    ("aa", "ab"),
                    ("aaa", "b"),
                    ("aaa", "a"),
                    ("aa", "aa"),
                    ("aaaa", "b"),
                ],
                &[0x61, 0x62],
            ),
            false,
        ),
        (
            (
                &["a", "d", "e", "de", "ade", "adeade", "ee"],
                &[("d", "e"), ("a", "de"), ("ade", "ade"), ("e", "e")],
                &[0x61, 0x64, 0x65],
            ),
            true,
        ),
        (
            (
                &["a", "b", "c", "ab", "ba", "bc", "abc", "babc", "ababc"],
                &[
                    ("a", "b"),
                    ("b", "a"),
                    ("b", "c"),
                    ("a", "bc"),
                    ("b", "abc"),
                    ("a", "babc"),
                ],
                &[0x61, 0x62, 0x63],
            ),
            true,
        ),
    ];
    for ((tokens, merges, alphabet), backtracks) in sets {
        let vocab: HashMap<String, u32> = tokens
            .iter()
            .enumerate()
            .map(|(i, t)| ((*t).to_owned(), i as u32))
            .collect();
        let merges: Vec<(String, String)> = merges
            .iter()
            .map(|(a, b)| ((*a).to_owned(), (*b).to_owned()))
            .collect();
        let json = serde_json::json!({"type": "BPE", "vocab": vocab, "merges": merges});
        let mut tok = Tokenizer::new(serde_json::from_str::<BPE>(&json.to_string()).unwrap());
        tok.with_pre_tokenizer(Some(ByteLevel::new(false, true, true)));
        let encoder = Encoder::new(&vocab, &merges, false).unwrap();
        assert!(encoder.monotone);
        assert_eq!(encoder.back.is_some(), backtracks, "{tokens:?}");
        let heap = heap_only(&encoder);
        let mut scratch = Scratch::default();
        let mut texts: Vec<Vec<u32>> = (0..3000).map(|_| runs_text(&mut state, alphabet)).collect();
        // And short runs, where merged neighbours meet.
        texts.extend((0..3000).map(|_| {
            (0..=lcg(&mut state) % 40)
                .map(|_| alphabet[lcg(&mut state) as usize % alphabet.len()])
                .collect()
        }));
        for t in texts {
            let expect = tok.encode_fast(as_string(&t).as_str(), false).unwrap();
            for encoder in [&encoder, &heap] {
                let mut ids = Vec::new();
                encoder.encode(&t, &mut scratch, &mut ids).unwrap();
                assert_eq!(ids, expect.get_ids(), "{:?}", as_string(&t));
            }
        }
    }
}

/// The backtracking encoder (with and without its pair memo) against the heap on many
/// trained vocabularies of a few symbols (the hardest case: long runs and many tokens
/// overlapping), and its choice of tokens: exactly those that the heap encodes as
/// themselves.
#[test]
fn backtracking_matches_the_heap() {
    let chars = byte_level_chars();
    let mut state = 33;
    for round in 0..24 {
        let alphabet: Vec<u32> = (0..2 + round % 4).map(|i| 0x61 + i).collect();
        let short = |state: &mut u64| -> Vec<u32> {
            (0..=lcg(state) % 60)
                .map(|_| alphabet[lcg(state) as usize % alphabet.len()])
                .collect()
        };
        let texts: Vec<Vec<u32>> = (0..200)
            .map(|i| {
                if i % 2 == 0 {
                    runs_text(&mut state, &alphabet)
                } else {
                    short(&mut state)
                }
            })
            .collect();
        let vocab_size = 0x80 + [20, 60, 200, 600][round as usize % 4];
        let trained = train(texts.iter().map(Vec::as_slice), 0x80, vocab_size, 2, 10_000);
        let vocab: HashMap<String, u32> = trained
            .vocab
            .iter()
            .enumerate()
            .map(|(i, t)| (t.clone(), i as u32))
            .collect();
        let merges: Vec<(String, String)> = trained
            .merges
            .iter()
            .map(|&(a, b)| {
                let t = |x: u32| trained.vocab[x as usize].clone();
                (t(a), t(b))
            })
            .collect();
        let encoder = Encoder::new(&vocab, &merges, false).unwrap();
        let back = encoder.back.as_ref().expect("trained merges backtrack");
        let heap = heap_only(&encoder);
        // And without the pair memo, as for vocabularies above `MEMO_TOKENS`.
        let mut unremembered = encoder.clone();
        if let Some(b) = unremembered.back.as_mut() {
            b.memo = Arc::from([]);
        }
        let mut scratch = Scratch::default();
        for _ in 0..1500 {
            let t = if lcg(&mut state).is_multiple_of(2) {
                runs_text(&mut state, &alphabet)
            } else {
                short(&mut state)
            };
            let (mut ours, mut plain, mut theirs) = (Vec::new(), Vec::new(), Vec::new());
            encoder.encode(&t, &mut scratch, &mut ours).unwrap();
            unremembered.encode(&t, &mut scratch, &mut plain).unwrap();
            heap.encode(&t, &mut scratch, &mut theirs).unwrap();
            assert_eq!(ours, theirs, "round {round}: {:?}", as_string(&t));
            assert_eq!(plain, theirs, "round {round}, no memo: {:?}", as_string(&t));
        }
        let mut byte_of = HashMap::new();
        for (b, c) in chars.iter().enumerate() {
            byte_of.insert(*c, b as u8);
        }
        let mut own = 0;
        for (token, &id) in &vocab {
            // Initial-alphabet characters outside the byte-level table spell no bytes.
            let Some(bytes) = token
                .chars()
                .map(|c| byte_of.get(&c).copied())
                .collect::<Option<Vec<u8>>>()
            else {
                continue;
            };
            scratch.bytes.clone_from(&bytes);
            let mut ids = Vec::new();
            heap.merge_bytes(&mut scratch, &mut ids).unwrap();
            let index = encoder.ids.binary_search(&id).unwrap() as u32;
            let in_trie = back.longest(&bytes, 0) == index
                && back.len[index as usize] as usize == bytes.len();
            assert_eq!(in_trie, ids == [id], "round {round}: {token:?}");
            own += usize::from(in_trie);
        }
        assert!(own > alphabet.len(), "round {round}");
    }
}

/// 65,536 merges: the ranks do not fit the dense table's `u16`, so every lookup goes
/// through the sorted per-symbol lists (binary search, 256 merges per left symbol).
#[test]
fn sparse_lookups_when_ranks_exceed_16_bits() {
    let chars = byte_level_chars();
    let mut vocab: HashMap<String, u32> =
        (0..256).map(|b| (chars[b].to_string(), b as u32)).collect();
    let mut state = 5;
    let mut pairs: Vec<(usize, usize)> = (0..256)
        .flat_map(|a| (0..256).map(move |b| (a, b)))
        .collect();
    // A shuffled rank order, so that rank and position in the lists differ.
    for i in (1..pairs.len()).rev() {
        pairs.swap(i, lcg(&mut state) as usize % (i + 1));
    }
    let merges: Vec<(String, String)> = pairs
        .iter()
        .map(|&(a, b)| (chars[a].to_string(), chars[b].to_string()))
        .collect();
    for (k, (a, b)) in merges.iter().enumerate() {
        vocab.insert(format!("{a}{b}"), 256 + k as u32);
    }
    let json = serde_json::json!({"type": "BPE", "vocab": vocab, "merges": merges});
    let mut tok = Tokenizer::new(serde_json::from_str::<BPE>(&json.to_string()).unwrap());
    tok.with_pre_tokenizer(Some(ByteLevel::new(false, true, true)));
    let encoder = Encoder::new(&vocab, &merges, false).unwrap();
    assert!(encoder.monotone && encoder.dense.is_empty());
    let mut scratch = Scratch::default();
    let alphabet: Vec<u32> = (0x61..=0x7A).collect();
    for _ in 0..300 {
        let t = runs_text(&mut state, &alphabet);
        let expect = tok.encode_fast(as_string(&t).as_str(), false).unwrap();
        let mut ids = Vec::new();
        encoder.encode(&t, &mut scratch, &mut ids).unwrap();
        assert_eq!(ids, expect.get_ids(), "{:?}", as_string(&t));
    }
}

/// Merges that a trainer would not write (a token used before it is made, and
/// `ignore_merges`) go through the crate's heap order and give its ids.
#[test]
fn foreign_merges_match_the_crate() {
    let chars = byte_level_chars();
    let letters: Vec<String> = (b'a'..=b'e')
        .map(|b| chars[usize::from(b)].to_string())
        .collect();
    let mut vocab: HashMap<String, u32> = letters
        .iter()
        .enumerate()
        .map(|(i, s)| (s.clone(), i as u32))
        .collect();
    for t in ["ab", "abc", "bc", "cd", "abcd", "dd", "ddd", "dddd"] {
        let id = vocab.len() as u32;
        vocab.insert(t.into(), id);
    }
    let merges: Vec<(String, String)> = [
        ("ab", "c"),
        ("a", "b"),
        ("b", "c"),
        ("abc", "d"),
        ("d", "d"),
        ("c", "d"),
        ("dd", "d"),
        ("dd", "dd"),
    ]
    .iter()
    .map(|(a, b)| ((*a).to_owned(), (*b).to_owned()))
    .collect();
    for ignore in [false, true] {
        let json = serde_json::json!({
            "type": "BPE", "ignore_merges": ignore, "vocab": vocab, "merges": merges,
        });
        let model: BPE = serde_json::from_str(&json.to_string()).unwrap();
        let mut tok = Tokenizer::new(model);
        tok.with_pre_tokenizer(Some(ByteLevel::new(false, true, true)));
        let encoder = Encoder::new(&vocab, &merges, ignore).unwrap();
        assert!(!encoder.monotone);
        let mut state = 9;
        let mut scratch = Scratch::default();
        for _ in 0..2000 {
            let len = 1 + lcg(&mut state) as usize % 12;
            let cps: Vec<u32> = (0..len)
                .map(|_| u32::from(b'a') + (lcg(&mut state) % 5) as u32)
                .collect();
            let s = as_string(&cps);
            let expect = tok.encode_fast(s.as_str(), false).unwrap();
            let mut ids = Vec::new();
            encoder.encode(&cps, &mut scratch, &mut ids).unwrap();
            assert_eq!(ids, expect.get_ids(), "{s:?}, ignore_merges {ignore}");
        }
    }
}
