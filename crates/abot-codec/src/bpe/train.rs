//! The BPE trainer: the merges of the most frequent pairs, as the crate's BpeTrainer.

use super::{byte_level_chars, pack, split, unpack, BinaryHeap, Fast, Ordering};

/// A trained BPE: tokens by id, and the merges in the order the trainer made them (a pair can
/// appear twice; the later one is its rank, as in the crate).
pub(crate) struct Trained {
    pub(crate) vocab: Vec<String>,
    pub(crate) merges: Vec<(u32, u32)>,
}

/// One entry of the trainer's queue: the crate's `Merge`, with its order (highest count first,
/// then the smallest pair) and its lazily refreshed counts.
struct Merge {
    count: u64,
    pair: u64,
    pos: Vec<u32>,
}

impl PartialEq for Merge {
    fn eq(&self, other: &Self) -> bool {
        self.count == other.count && self.pair == other.pair
    }
}
impl Eq for Merge {}
impl PartialOrd for Merge {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Merge {
    fn cmp(&self, other: &Self) -> Ordering {
        // Packing (a, b) as a·2³² + b keeps the crate's lexicographic pair order.
        self.count
            .cmp(&other.count)
            .then_with(|| other.pair.cmp(&self.pair))
    }
}

/// Adds `i` to a position list unless it was the last one added (the lists are built word by
/// word, so this keeps them free of repeats).
fn add_pos(list: &mut Vec<u32>, i: u32) {
    if list.last() != Some(&i) {
        list.push(i);
    }
}

/// Trains on `texts` (code points per chunk) exactly as `BpeTrainer` with the ByteLevel
/// pre-tokenizer: `alphabet` extra characters `0..alphabet` as the initial alphabet, no special
/// tokens, `min_frequency`, `vocab_size` and `max_token_length` (in characters).
// One function on purpose: it follows the crate's `do_train` step by step.
#[allow(clippy::too_many_lines)]
pub(crate) fn train<'a>(
    texts: impl Iterator<Item = &'a [u32]>,
    alphabet: u32,
    vocab_size: usize,
    min_frequency: u64,
    max_token_length: usize,
) -> Trained {
    // 1. Count pre-tokens by their bytes, in first-seen order (any order gives the same result;
    //    this one is reproducible).
    let mut index: Fast<Vec<u8>, u32> = Fast::default();
    let mut words_bytes: Vec<Vec<u8>> = Vec::new();
    let mut counts: Vec<u64> = Vec::new();
    let mut buf = Vec::new();
    for cps in texts {
        split(cps, |s, e| {
            buf.clear();
            for &cp in &cps[s..e] {
                let mut tmp = [0; 4];
                if let Some(ch) = char::from_u32(cp) {
                    buf.extend_from_slice(ch.encode_utf8(&mut tmp).as_bytes());
                }
            }
            if let Some(&i) = index.get(buf.as_slice()) {
                counts[i as usize] += 1;
            } else {
                index.insert(buf.clone(), words_bytes.len() as u32);
                words_bytes.push(buf.clone());
                counts.push(1);
            }
        });
    }
    drop(index);

    // 2. The alphabet: every byte-level character seen, and the initial one, by code point.
    let chars = byte_level_chars();
    let mut seen = [false; 256];
    for w in &words_bytes {
        for &b in w {
            seen[usize::from(b)] = true;
        }
    }
    let mut alpha: Vec<char> = (0..alphabet).filter_map(char::from_u32).collect();
    alpha.extend((0..256).filter(|&b| seen[b]).map(|b| chars[b]));
    alpha.sort_unstable();
    alpha.dedup();
    let mut vocab: Vec<String> = alpha.iter().map(char::to_string).collect();
    let mut ids: Fast<String, u32> = vocab
        .iter()
        .enumerate()
        .map(|(i, t)| (t.clone(), i as u32))
        .collect();
    let mut byte_id = [0u32; 256];
    for (b, ch) in chars.iter().enumerate() {
        if seen[b] {
            byte_id[b] = ids[&ch.to_string()];
        }
    }

    // 3. Words as (id, length in characters) symbols; 4. pair counts and where they occur.
    let mut words: Vec<Vec<(u32, u32)>> = words_bytes
        .iter()
        .map(|w| w.iter().map(|&b| (byte_id[usize::from(b)], 1)).collect())
        .collect();
    drop(words_bytes);
    let mut pair_counts: Fast<u64, i64> = Fast::default();
    let mut where_to_update: Fast<u64, Vec<u32>> = Fast::default();
    for (i, w) in words.iter().enumerate() {
        for win in w.windows(2) {
            let p = pack(win[0].0, win[1].0);
            *pair_counts.entry(p).or_default() += counts[i] as i64;
            add_pos(where_to_update.entry(p).or_default(), i as u32);
        }
    }
    let mut queue = BinaryHeap::with_capacity(pair_counts.len());
    for (pair, pos) in where_to_update.drain() {
        let count = pair_counts[&pair];
        if count > 0 {
            queue.push(Merge {
                count: count as u64,
                pair,
                pos,
            });
        }
    }

    // 5. Merges, with the crate's stale-entry refresh and stopping rules.
    let mut merges = Vec::new();
    let mut changes: Vec<(u64, i32, u32)> = Vec::new();
    while ids.len() < vocab_size {
        let Some(mut top) = queue.pop() else { break };
        let current = pair_counts[&top.pair];
        if top.count as i64 != current {
            top.count = current as u64;
            queue.push(top);
            continue;
        }
        if top.count < 1 || min_frequency > top.count {
            break;
        }
        let (a, b) = unpack(top.pair);
        let token = format!("{}{}", vocab[a as usize], vocab[b as usize]);
        let new = if let Some(&id) = ids.get(&token) {
            id
        } else {
            let id = vocab.len() as u32;
            ids.insert(token.clone(), id);
            vocab.push(token);
            id
        };
        merges.push((a, b));
        changes.clear();
        for &i in &top.pos {
            merge_pair_in_word(
                &mut words[i as usize],
                a,
                b,
                new,
                max_token_length,
                |p, c| {
                    changes.push((p, c, i));
                },
            );
        }
        for &(pair, change, i) in &changes {
            *pair_counts.entry(pair).or_default() += i64::from(change) * counts[i as usize] as i64;
            if change > 0 {
                add_pos(where_to_update.entry(pair).or_default(), i);
            }
        }
        for (pair, pos) in where_to_update.drain() {
            let count = pair_counts[&pair];
            if count > 0 {
                queue.push(Merge {
                    count: count as u64,
                    pair,
                    pos,
                });
            }
        }
    }
    Trained { vocab, merges }
}

/// Merges every non-overlapping (a, b) of `word` left to right into `new`, reporting the pair
/// count changes as the crate's `Word::merge` does (a new pair longer than `max_length`
/// characters is merged but not counted).
fn merge_pair_in_word(
    word: &mut Vec<(u32, u32)>,
    a: u32,
    b: u32,
    new: u32,
    max_length: usize,
    mut change: impl FnMut(u64, i32),
) {
    let n = word.len();
    let (mut r, mut w) = (0, 0);
    while r < n {
        if word[r].0 == a && r + 1 < n && word[r + 1].0 == b {
            let len = word[r].1 + word[r + 1].1;
            if w > 0 {
                let prev = word[w - 1];
                change(pack(prev.0, a), -1);
                if ((prev.1 + len) as usize) < max_length {
                    change(pack(prev.0, new), 1);
                }
            }
            if r + 2 < n {
                let next = word[r + 2];
                change(pack(b, next.0), -1);
                if ((next.1 + len) as usize) < max_length {
                    change(pack(new, next.0), 1);
                }
            }
            word[w] = (new, len);
            r += 2;
        } else {
            word[w] = word[r];
            r += 1;
        }
        w += 1;
    }
    word.truncate(w);
}
