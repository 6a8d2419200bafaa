//! FAST's byte-level BPE — the GPT-2 pre-tokenizer split, encoding and training — giving
//! exactly what the `tokenizers` crate gives for FAST's configuration (ByteLevel pre-tokenizer
//! with the GPT-2 regex, a BPE without unk token, dropout, prefixes or byte fallback, the
//! BpeTrainer with min_frequency 2), only faster: no offsets, no per-token strings, no regex
//! engine per call, no parallel bookkeeping for sets of a few words. The `tokenizers` crate
//! still reads and writes tokenizer.json, and the tests compare ids, vocabularies and merges
//! with it (and, in Python, with the `tokenizers` package).

use std::cmp::{Ordering, Reverse};
use std::collections::{BinaryHeap, HashMap};
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, OnceLock};
use tokenizers::utils::SysRegex;

/// Multiply-mix hashing: keys are packed id pairs and short byte strings, and the maps are
/// probed millions of times per fit, where SipHash would dominate.
#[derive(Default)]
pub(crate) struct MixHasher(u64);

const MIX: u64 = 0x9E37_79B9_7F4A_7C15;

impl Hasher for MixHasher {
    fn finish(&self) -> u64 {
        // hashbrown takes the bucket from the low bits and the tag from the top seven.
        self.0 ^ (self.0 >> 32)
    }
    fn write(&mut self, bytes: &[u8]) {
        let mut chunks = bytes.chunks_exact(8);
        for c in &mut chunks {
            let mut w = [0; 8];
            w.copy_from_slice(c);
            self.write_u64(u64::from_le_bytes(w));
        }
        let mut w = [0; 8];
        w[..chunks.remainder().len()].copy_from_slice(chunks.remainder());
        self.write_u64(u64::from_le_bytes(w) ^ (bytes.len() as u64) << 56);
    }
    fn write_u64(&mut self, x: u64) {
        self.0 = (self.0.rotate_left(23) ^ x).wrapping_mul(MIX);
    }
    fn write_usize(&mut self, x: usize) {
        self.write_u64(x as u64);
    }
}

type Fast<K, V> = HashMap<K, V, BuildHasherDefault<MixHasher>>;

fn pack(a: u32, b: u32) -> u64 {
    (u64::from(a) << 32) | u64::from(b)
}

fn unpack(p: u64) -> (u32, u32) {
    ((p >> 32) as u32, p as u32)
}

/// GPT-2's byte ↔ character table, which the ByteLevel pre-tokenizer and decoder use: printable
/// bytes stand for themselves, the others are shifted to U+0100 and up.
pub(crate) fn byte_level_chars() -> [char; 256] {
    let mut table = ['\0'; 256];
    let mut shifted = 0u32;
    for b in 0..=255u8 {
        let keeps = matches!(b, b'!'..=b'~' | 0xA1..=0xAC | 0xAE..=0xFF);
        let cp = if keeps {
            u32::from(b)
        } else {
            shifted += 1;
            255 + shifted
        };
        // Every value is below U+0144, far from the surrogates.
        table[usize::from(b)] = char::from_u32(cp).unwrap_or('\0');
    }
    table
}

/// The character classes of the GPT-2 split: `\p{L}`, `\p{N}`, `\s` and the rest.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum Class {
    Other,
    Letter,
    Number,
    Space,
}

const CLASSES: [Class; 4] = [Class::Other, Class::Letter, Class::Number, Class::Space];

/// Oniguruma's own Unicode tables (the regex engine `tokenizers` splits with), so the classes
/// cannot drift from it with a Unicode version.
fn class_patterns() -> &'static [(Class, SysRegex); 3] {
    static PATTERNS: OnceLock<[(Class, SysRegex); 3]> = OnceLock::new();
    PATTERNS.get_or_init(|| {
        let re = |p: &str| match SysRegex::new(p) {
            Ok(r) => r,
            // The three patterns are constants that Oniguruma has always accepted.
            Err(e) => panic!("oniguruma rejects {p}: {e}"),
        };
        [
            (Class::Letter, re(r"\p{L}+")),
            (Class::Number, re(r"\p{N}+")),
            (Class::Space, re(r"\s+")),
        ]
    })
}

/// Classes of the Basic Multilingual Plane, one byte each, found by running the patterns once
/// over all of it; the astral planes (which a FAST vocabulary cannot spell) ask the engine.
fn bmp_classes() -> &'static [u8] {
    static TABLE: OnceLock<Vec<u8>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let text: String = (0..0x1_0000u32).filter_map(char::from_u32).collect();
        let mut table = vec![Class::Other as u8; 0x1_0000];
        for (class, re) in class_patterns() {
            for (start, end) in re.find_iter(&text) {
                for c in text[start..end].chars() {
                    table[c as usize] = *class as u8;
                }
            }
        }
        table
    })
}

#[cfg(test)]
fn class_of(cp: u32) -> Class {
    class_in(bmp_classes(), cp)
}

#[inline]
fn class_in(bmp: &[u8], cp: u32) -> Class {
    if let Some(&c) = bmp.get(cp as usize) {
        return CLASSES[usize::from(c)];
    }
    astral_class(cp)
}

#[cold]
fn astral_class(cp: u32) -> Class {
    let Some(ch) = char::from_u32(cp) else {
        return Class::Other;
    };
    let s = ch.to_string();
    class_patterns()
        .iter()
        .find(|(_, re)| re.find_iter(&s).next().is_some())
        .map_or(Class::Other, |(class, _)| *class)
}

/// The pre-tokens of `cps` under the GPT-2 pattern
/// `'s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+`, matched
/// leftmost-first as Oniguruma does, as `(start, end)` ranges that tile `cps`.
pub(crate) fn split(cps: &[u32], mut word: impl FnMut(usize, usize)) {
    let n = cps.len();
    let bmp = bmp_classes();
    let class = |i: usize| class_in(bmp, cps[i]);
    let run = |mut i: usize, c: Class| {
        while i < n && class(i) == c {
            i += 1;
        }
        i
    };
    let mut p = 0;
    while p < n {
        let c = cps[p];
        let at = |i: usize| cps.get(p + i).copied().unwrap_or(0);
        // 's 't 'm 'd, then 're 've 'll (ASCII only, case-sensitive).
        let contraction = match (c, at(1), at(2)) {
            (0x27, 0x73 | 0x74 | 0x6D | 0x64, _) => 2,
            (0x27, 0x72 | 0x76, 0x65) | (0x27, 0x6C, 0x6C) => 3,
            _ => 0,
        };
        let end = if contraction > 0 {
            p + contraction
        } else {
            match class(p) {
                Class::Space => {
                    // ` ?X+` with X the next character's class, when a space precedes it.
                    let next = (c == 0x20 && p + 1 < n).then(|| class(p + 1));
                    if let Some(k @ (Class::Letter | Class::Number | Class::Other)) = next {
                        run(p + 1, k)
                    } else {
                        let q = run(p, Class::Space);
                        // `\s+(?!\S)` gives the last space to the word that follows.
                        if q == n || q - p == 1 {
                            q
                        } else {
                            q - 1
                        }
                    }
                }
                k => run(p, k),
            }
        };
        word(p, end);
        p = end;
    }
}

/// A left symbol with more merges than this gets a dense row in the encoder's table…
const DENSE_FROM: u32 = 2;
/// …up to this many entries in all (1 MiB of `u16` ranks), the symbols with the most merges
/// first. Ranks, not (rank, merged) pairs: at a quarter of the size the table stays in L2, and
/// a miss there was the encoder's largest single cost.
const DENSE_ENTRIES: usize = 1 << 19;

/// Why a chunk's text cannot be encoded: a byte the vocabulary lacks (the crate would drop it).
#[derive(Debug)]
pub(crate) struct Unspellable;

/// Encodes pre-tokens with the merges of a trained BPE, giving what `tokenizers`'
/// `Word::merge_all` gives: repeatedly the pair of lowest rank, the leftmost among equals.
#[derive(Clone)]
pub(crate) struct Encoder {
    /// Symbol of each byte's byte-level character (`u32::MAX` when absent).
    byte_ids: [u32; 256],
    /// The vocabulary's ids in increasing order. The encoder works on their indices here, so
    /// that the merges can sit in one small table indexed by the left symbol.
    ids: Vec<u32>,
    /// Where the merges of left symbol `a` start in `pairs` (and `a + 1`'s, where they end).
    first: Vec<u32>,
    /// (right, rank, merged) of each merge, by left symbol, then right; the rank of a pair
    /// listed twice is its last.
    pairs: Vec<(u32, u32, u32)>,
    /// Symbols that start many merges (the zero coefficient's character above all) have a
    /// row of `dense` instead: per left symbol its row, or `u32::MAX`.
    row: Vec<u32>,
    /// Rank by right symbol, one row per such left symbol (`u16::MAX`: no merge). Empty when
    /// the ranks do not fit in 16 bits.
    dense: Vec<u16>,
    /// (left, right, merged) by rank (`u32::MAX` for ranks a later duplicate took over).
    by_rank: Vec<(u32, u32, u32)>,
    /// Every merge that uses a token ranks after every merge that makes it — true of merges
    /// learned in order, and what the backtracking encoder needs: that undoing merges in
    /// falling rank takes a token apart in the reverse of the order BPE built it.
    monotone: bool,
    /// With `ignore_merges`, whole pre-tokens found in the vocabulary (by their bytes).
    whole: Option<Fast<Box<[u8]>, u32>>,
    /// The backtracking encoder, where the merges allow it (see [`Backtrack`]).
    back: Option<Backtrack>,
}

/// A symbol of the text being merged; `next < 0` ends its word, `len == 0` marks it merged away.
#[derive(Clone, Copy)]
struct Sym {
    c: u32,
    prev: i32,
    next: i32,
    len: u32,
}

/// Buffers reused across the chunks of a batch.
#[derive(Default)]
pub(crate) struct Scratch {
    bytes: Vec<u8>,
    syms: Vec<Sym>,
    heap: BinaryHeap<Reverse<(u32, u32, u32)>>,
    /// The backtracking encoder's tokens so far, and per byte position whether an encoding
    /// can still end there.
    tokens: Vec<u32>,
    open: Vec<u64>,
}

impl Encoder {
    /// From the vocabulary (token → id) and the merges in rank order, as in tokenizer.json.
    pub(crate) fn new(
        vocab: &HashMap<String, u32>,
        merges: &[(String, String)],
        ignore_merges: bool,
    ) -> Result<Self, String> {
        let chars = byte_level_chars();
        let mut ids: Vec<u32> = vocab.values().copied().collect();
        ids.sort_unstable();
        ids.dedup();
        let index = |id: u32| ids.binary_search(&id).unwrap_or(usize::MAX) as u32;
        let mut byte_ids = [u32::MAX; 256];
        for (b, ch) in chars.iter().enumerate() {
            if let Some(&id) = vocab.get(&ch.to_string()) {
                byte_ids[b] = index(id);
            }
        }
        let mut map = Fast::default();
        let mut by_rank = vec![(u32::MAX, u32::MAX, u32::MAX); merges.len()];
        for (rank, (a, b)) in merges.iter().enumerate() {
            let id = |t: &str| {
                vocab
                    .get(t)
                    .map(|&id| index(id))
                    .ok_or_else(|| format!("merge token {t:?} is not in the vocabulary"))
            };
            let (a, b, m) = (id(a)?, id(b)?, id(&format!("{a}{b}"))?);
            if let Some((old, _)) = map.insert(pack(a, b), (rank as u32, m)) {
                by_rank[old as usize] = (u32::MAX, u32::MAX, u32::MAX);
            }
            by_rank[rank] = (a, b, m);
        }
        let mut sorted: Vec<(u64, (u32, u32))> = map.iter().map(|(&p, &v)| (p, v)).collect();
        sorted.sort_unstable_by_key(|&(p, _)| p);
        let mut first = vec![0u32; ids.len() + 1];
        for &(p, _) in &sorted {
            first[unpack(p).0 as usize + 1] += 1;
        }
        for a in 0..ids.len() {
            first[a + 1] += first[a];
        }
        let pairs: Vec<(u32, u32, u32)> = sorted
            .iter()
            .map(|&(p, (rank, m))| (unpack(p).1, rank, m))
            .collect();
        let n = ids.len();
        let mut heavy: Vec<usize> = (0..n)
            .filter(|&a| first[a + 1] - first[a] > DENSE_FROM)
            .collect();
        heavy.sort_by_key(|&a| Reverse(first[a + 1] - first[a]));
        let rows = if merges.len() < usize::from(u16::MAX) {
            DENSE_ENTRIES / n.max(1)
        } else {
            0
        };
        heavy.truncate(rows);
        let mut row = vec![u32::MAX; n];
        let mut dense = vec![u16::MAX; heavy.len() * n];
        for (r, &a) in heavy.iter().enumerate() {
            row[a] = r as u32;
            for &(b, rank, _) in &pairs[first[a] as usize..first[a + 1] as usize] {
                dense[r * n + b as usize] = rank as u16;
            }
        }
        // The latest rank that makes each token, against the earliest that uses it.
        let mut made: Fast<u32, u32> = Fast::default();
        let mut used: Fast<u32, u32> = Fast::default();
        for (&p, &(rank, m)) in &map {
            let (a, b) = unpack(p);
            let e = made.entry(m).or_insert(rank);
            *e = (*e).max(rank);
            for t in [a, b] {
                let e = used.entry(t).or_insert(rank);
                *e = (*e).min(rank);
            }
        }
        let monotone = made
            .iter()
            .all(|(t, &r)| used.get(t).is_none_or(|&u| u > r));
        let whole = ignore_merges.then(|| {
            let mut byte_of = HashMap::with_capacity(256);
            for (b, c) in chars.iter().enumerate() {
                byte_of.insert(*c, b as u8);
            }
            vocab
                .iter()
                .filter_map(|(t, &id)| {
                    let bytes: Option<Vec<u8>> =
                        t.chars().map(|c| byte_of.get(&c).copied()).collect();
                    bytes.map(|b| (b.into_boxed_slice(), id))
                })
                .collect()
        });
        Ok(Self {
            byte_ids,
            ids,
            first,
            pairs,
            row,
            dense,
            by_rank,
            monotone,
            whole,
            back: None,
        }
        .with_backtracking(vocab, &chars))
    }

    /// Adds the backtracking encoder, where the merges allow it.
    fn with_backtracking(mut self, vocab: &HashMap<String, u32>, chars: &[char; 256]) -> Self {
        if self.monotone && self.whole.is_none() {
            self.back = Backtrack::new(&self, vocab, chars);
        }
        self
    }

    /// The rank of the pair (a, b), if it merges.
    #[inline]
    fn rank(&self, a: u32, b: u32) -> Option<u32> {
        let a = a as usize;
        let row = self.row[a];
        if row != u32::MAX {
            let rank = self.dense[row as usize * self.ids.len() + b as usize];
            return (rank != u16::MAX).then_some(u32::from(rank));
        }
        let of_a = &self.pairs[self.first[a] as usize..self.first[a + 1] as usize];
        let hit = if of_a.len() <= DENSE_FROM as usize {
            of_a.iter().find(|p| p.0 == b)
        } else {
            of_a.binary_search_by_key(&b, |p| p.0)
                .ok()
                .map(|i| &of_a[i])
        };
        hit.map(|&(_, rank, _)| rank)
    }

    /// (rank, merged symbol) of the pair (a, b), if it merges.
    #[inline]
    fn lookup(&self, a: u32, b: u32) -> Option<(u32, u32)> {
        self.rank(a, b).map(|r| (r, self.by_rank[r as usize].2))
    }

    /// Appends the ids of the text `cps` (code points) to `out`.
    pub(crate) fn encode(
        &self,
        cps: &[u32],
        scratch: &mut Scratch,
        out: &mut Vec<u32>,
    ) -> Result<(), Unspellable> {
        let mut ok = true;
        split(cps, |s, e| {
            ok = ok
                && match &self.back {
                    Some(back) => self.backtrack(back, &cps[s..e], scratch, out),
                    None => self.merge_word(&cps[s..e], scratch, out),
                }
                .is_ok();
        });
        if ok {
            Ok(())
        } else {
            Err(Unspellable)
        }
    }

    /// Appends the ids of one pre-token, found by backtracking: the longest token that
    /// matches next, unless it cannot follow the last one (then shorter ones, and where none
    /// fits, the last token is taken back). Each position where no encoding of the rest can
    /// start is marked, so no position is tried twice and the walk stays linear.
    fn backtrack(
        &self,
        back: &Backtrack,
        cps: &[u32],
        scratch: &mut Scratch,
        out: &mut Vec<u32>,
    ) -> Result<(), Unspellable> {
        let Scratch {
            bytes,
            tokens,
            open,
            ..
        } = scratch;
        bytes.clear();
        for &cp in cps {
            if cp < 0x80 {
                bytes.push(cp as u8);
            } else {
                let ch = char::from_u32(cp).ok_or(Unspellable)?;
                bytes.extend_from_slice(ch.encode_utf8(&mut [0; 4]).as_bytes());
            }
        }
        if bytes
            .iter()
            .any(|&b| self.byte_ids[usize::from(b)] == u32::MAX)
        {
            return Err(Unspellable);
        }
        let n = bytes.len();
        open.clear();
        open.resize(n / 64 + 1, u64::MAX);
        tokens.clear();
        let mut pos = 0;
        let mut next = back.longest(bytes, 0);
        while pos < n {
            let last = tokens.last().copied();
            let mut t = next;
            loop {
                let end = pos + back.len[t as usize] as usize;
                let fits = open[end / 64] >> (end % 64) & 1 == 1;
                if fits && last.is_none_or(|l| back.follows(self, l, t)) {
                    tokens.push(t);
                    pos = end;
                    if pos < n {
                        next = back.longest(bytes, pos);
                    }
                    break;
                }
                t = back.shorter[t as usize];
                if t == u32::MAX {
                    // Nothing fits here: drop the last token and try its shorter prefixes.
                    open[pos / 64] &= !(1 << (pos % 64));
                    let last = tokens.pop().expect("a single byte always follows");
                    pos -= back.len[last as usize] as usize;
                    next = last;
                    break;
                }
            }
        }
        out.extend(tokens.iter().map(|&t| self.ids[t as usize]));
        Ok(())
    }

    /// Appends the ids of one pre-token, merged with the crate's heap: for merges that the
    /// backtracking encoder does not take.
    fn merge_word(
        &self,
        cps: &[u32],
        scratch: &mut Scratch,
        out: &mut Vec<u32>,
    ) -> Result<(), Unspellable> {
        scratch.bytes.clear();
        for &cp in cps {
            let ch = char::from_u32(cp).ok_or(Unspellable)?;
            scratch
                .bytes
                .extend_from_slice(ch.encode_utf8(&mut [0; 4]).as_bytes());
        }
        self.merge_bytes(scratch, out)
    }

    /// `merge_word` on the bytes in `scratch.bytes`.
    fn merge_bytes(&self, scratch: &mut Scratch, out: &mut Vec<u32>) -> Result<(), Unspellable> {
        let Scratch {
            bytes, syms, heap, ..
        } = scratch;
        if let Some(id) = self.whole.as_ref().and_then(|w| w.get(bytes.as_slice())) {
            out.push(*id);
            return Ok(());
        }
        syms.clear();
        let last = bytes.len() as i32 - 1;
        for (i, &b) in bytes.iter().enumerate() {
            let c = self.byte_ids[usize::from(b)];
            if c == u32::MAX {
                return Err(Unspellable);
            }
            let i = i as i32;
            syms.push(Sym {
                c,
                prev: i - 1,
                next: if i == last { -1 } else { i + 1 },
                len: 1,
            });
        }
        // A min-heap on (rank, position), as `tokenizers` keeps it.
        heap.clear();
        for i in 0..syms.len().saturating_sub(1) {
            if let Some((rank, new)) = self.lookup(syms[i].c, syms[i + 1].c) {
                heap.push(Reverse((rank, i as u32, new)));
            }
        }
        while let Some(Reverse((_, pos, new))) = heap.pop() {
            let pos = pos as usize;
            let cur = syms[pos];
            if cur.len == 0 || cur.next < 0 {
                continue;
            }
            let right = syms[cur.next as usize];
            // The crate's staleness test: the pair now at `pos` must still merge into `new`.
            if self.lookup(cur.c, right.c).map(|m| m.1) != Some(new) {
                continue;
            }
            for (at, l, r) in merge_right(syms, pos, new).into_iter().flatten() {
                if let Some((rank, id)) = self.lookup(l, r) {
                    heap.push(Reverse((rank, at as u32, id)));
                }
            }
        }
        out.extend(
            syms.iter()
                .filter(|s| s.len != 0)
                .map(|s| self.ids[s.c as usize]),
        );
        Ok(())
    }
}

/// Merges the symbol at `pos` with the next one of its word into `new`, and returns the pairs
/// this forms — (left position, left id, right id) with the previous and with the following
/// symbol, where there is one.
fn merge_right(syms: &mut [Sym], pos: usize, new: u32) -> [Option<(usize, u32, u32)>; 2] {
    let cur = syms[pos];
    let right = syms[cur.next as usize];
    syms[pos] = Sym {
        c: new,
        prev: cur.prev,
        next: right.next,
        len: cur.len + right.len,
    };
    syms[cur.next as usize].len = 0;
    let before = (cur.prev >= 0).then(|| {
        let p = cur.prev as usize;
        (p, syms[p].c, new)
    });
    let after = (right.next >= 0).then(|| {
        let n = right.next as usize;
        syms[n].prev = pos as i32;
        (pos, new, syms[n].c)
    });
    [before, after]
}

/// The backtracking encoder of GitHub's `bpe` crate, rebuilt on this encoder's ranks. BPE's
/// output is the one sequence of tokens in which every token is its own encoding and every two
/// neighbours are the encoding of their concatenation; so the encoder can go left to right,
/// taking the longest token that follows the last one. It needs every token made by one merge
/// only (else which merge made it depends on the text), and monotone merges; other merges go
/// to the crate's heap. Tokens that are not their own encoding never appear and are left out.
#[derive(Clone)]
struct Backtrack {
    /// Per byte its column in the trie (0: in no token).
    column: [u16; 256],
    /// Trie of the tokens' bytes as a double array: the child of the node in slot `s` by
    /// column `c` is slot `slots[s].base + c` if that slot's owner is `s`. A dense table
    /// (nodes × columns) was 2 MiB for a FAST vocabulary of 1,024 and missed the cache at
    /// every byte; this is a few tens of KiB.
    slots: Vec<Slot>,
    /// Per token: its length in bytes, the longest token that is a proper prefix of it
    /// (`u32::MAX`: none), and the merge that made it — (left, right, rank + 1), 0 for a byte.
    len: Vec<u32>,
    shorter: Vec<u32>,
    made: Vec<(u32, u32, u32)>,
    /// Per pair of tokens two bits, filled as pairs come up: known, and whether the second
    /// follows the first. Shared by clones; empty for vocabularies above `MEMO_TOKENS`.
    memo: Arc<[AtomicU64]>,
}

/// A slot of `Backtrack`'s trie: where its children start, its parent's slot (`u32::MAX`:
/// free) and the token it spells (`u32::MAX`: none).
#[derive(Clone, Copy)]
struct Slot {
    base: u32,
    owner: u32,
    token: u32,
}

/// The largest vocabulary whose pairs `Backtrack` remembers (2 bits a pair: 4 MiB).
const MEMO_TOKENS: usize = 4096;

impl Backtrack {
    /// `None` where a token is made by two merges, or where the dense trie it starts from
    /// would pass 4 M entries (32 MiB; a FAST vocabulary of 1,024 needs about half a million).
    fn new(enc: &Encoder, vocab: &HashMap<String, u32>, chars: &[char; 256]) -> Option<Self> {
        let n = enc.ids.len();
        let mut made = vec![(u32::MAX, u32::MAX, 0u32); n];
        for (rank, &(a, b, m)) in enc.by_rank.iter().enumerate() {
            if a == u32::MAX {
                continue;
            }
            if made[m as usize].2 != 0 {
                return None;
            }
            made[m as usize] = (a, b, rank as u32 + 1);
        }
        let mut byte_of = HashMap::with_capacity(256);
        for (b, c) in chars.iter().enumerate() {
            byte_of.insert(*c, b as u8);
        }
        let mut bytes: Vec<Option<Vec<u8>>> = vec![None; n];
        for (t, &id) in vocab {
            let i = enc.ids.binary_search(&id).ok()?;
            bytes[i] = t.chars().map(|c| byte_of.get(&c).copied()).collect();
        }
        let memo = if n <= MEMO_TOKENS {
            (0..(n * n).div_ceil(32))
                .map(|_| AtomicU64::new(0))
                .collect()
        } else {
            Arc::from([])
        };
        let mut back = Self {
            column: [0; 256],
            slots: Vec::new(),
            len: bytes
                .iter()
                .map(|b| b.as_ref().map_or(0, |b| b.len() as u32))
                .collect(),
            shorter: vec![u32::MAX; n],
            made,
            memo,
        };
        // Which tokens are their own encoding: a byte is; a merged token is when its two
        // halves are and they meet as themselves — `follows` with the merge's own rank as
        // the limit, in rank order so the halves are known first.
        let mut own = vec![false; n];
        for (t, b) in bytes.iter().enumerate() {
            own[t] = b.as_ref().is_some_and(|b| b.len() == 1) && back.made[t].2 == 0;
        }
        for &(a, b, m) in &enc.by_rank {
            if a != u32::MAX && bytes[m as usize].is_some() {
                let limit = back.made[m as usize].2 - 1;
                own[m as usize] =
                    own[a as usize] && own[b as usize] && back.follows_below(enc, a, b, limit);
            }
        }
        let mut order: Vec<usize> = (0..n).filter(|&t| own[t]).collect();
        order.sort_by(|&x, &y| bytes[x].cmp(&bytes[y]));
        let mut columns = 1;
        for &t in &order {
            for &b in bytes[t].as_ref()? {
                if back.column[usize::from(b)] == 0 {
                    back.column[usize::from(b)] = columns as u16;
                    columns += 1;
                }
            }
        }
        // A dense trie first, (child node, token) by node and column, for the prefixes; then
        // the double array.
        let mut child = vec![(0, u32::MAX); columns];
        let mut nodes = 1;
        for &t in &order {
            let mut node = 0;
            let mut prefix = u32::MAX;
            let mut at = 0;
            for &b in bytes[t].as_ref()? {
                at = node * columns + usize::from(back.column[usize::from(b)]);
                if child[at].0 == 0 {
                    if (nodes + 1) * columns > 1 << 22 {
                        return None;
                    }
                    child[at].0 = nodes as u32;
                    child.resize((nodes + 1) * columns, (0, u32::MAX));
                    nodes += 1;
                }
                if child[at].1 != u32::MAX {
                    prefix = child[at].1;
                }
                node = child[at].0 as usize;
            }
            child[at].1 = t as u32;
            back.shorter[t] = prefix;
        }
        back.slots = double_array(&child, columns);
        Some(back)
    }

    /// The longest token that `bytes[pos..]` starts with (a single byte at least).
    #[inline]
    fn longest(&self, bytes: &[u8], pos: usize) -> u32 {
        let mut s = 0;
        let mut base = self.slots[0].base;
        let mut best = u32::MAX;
        for &b in &bytes[pos..] {
            let next = base as usize + usize::from(self.column[usize::from(b)]);
            let slot = self.slots[next];
            if slot.owner as usize != s {
                break;
            }
            if slot.token != u32::MAX {
                best = slot.token;
            }
            (s, base) = (next, slot.base);
        }
        best
    }

    /// Whether BPE encodes the bytes of `a` then `b` as `a`, `b`.
    #[inline]
    fn follows(&self, enc: &Encoder, a: u32, b: u32) -> bool {
        if self.memo.is_empty() {
            return self.follows_below(enc, a, b, u32::MAX);
        }
        let i = (a as usize * self.len.len() + b as usize) * 2;
        let (word, bit) = (&self.memo[i / 64], i % 64);
        let known = word.load(Relaxed) >> bit;
        if known & 1 == 1 {
            return known & 2 == 2;
        }
        let follows = self.follows_below(enc, a, b, u32::MAX);
        word.fetch_or((1 | u64::from(follows) << 1) << bit, Relaxed);
        follows
    }

    /// Whether BPE, run on the bytes of `a` then `b`, reaches `a`, `b` with no merge of rank
    /// below `limit` across the boundary. The merges that made `a` and `b` are undone, the
    /// later first: while the left side ends in a symbol the last undone merge made, a merge
    /// across of lower rank would have come first; on the right side, one of equal rank too,
    /// as BPE takes the leftmost of equal pairs.
    fn follows_below(&self, enc: &Encoder, mut a: u32, mut b: u32, mut limit: u32) -> bool {
        loop {
            if enc.rank(a, b).is_some_and(|r| r < limit) {
                return false;
            }
            let (ma, mb) = (self.made[a as usize], self.made[b as usize]);
            if ma.2 > mb.2 {
                limit = ma.2 - 1;
                a = ma.1;
            } else if mb.2 > 0 {
                limit = mb.2;
                b = mb.0;
            } else {
                return true;
            }
        }
    }
}

/// The double array of a dense trie (`child[node * columns + column]`, see `Backtrack::new`):
/// nodes in breadth-first order, each one's children at the first base where all of them fit.
/// Padded so that every base plus every column is a slot.
fn double_array(child: &[(u32, u32)], columns: usize) -> Vec<Slot> {
    const FREE: Slot = Slot {
        base: 0,
        owner: u32::MAX,
        token: u32::MAX,
    };
    let mut slots = vec![FREE; columns];
    // The root's slot is taken (no child can be placed there: every column is at least 1).
    slots[0].owner = 0;
    let mut queue = std::collections::VecDeque::from([(0usize, 0usize)]);
    let mut first_free = 1usize;
    let mut kids = Vec::new();
    while let Some((node, s)) = queue.pop_front() {
        kids.clear();
        for c in 1..columns {
            let (next, token) = child[node * columns + c];
            if next != 0 {
                kids.push((c, next as usize, token));
            }
        }
        let Some(&(c0, ..)) = kids.first() else {
            continue;
        };
        let free = |slots: &[Slot], i: usize| slots.get(i).is_none_or(|x| x.owner == u32::MAX);
        let mut base = first_free.saturating_sub(c0);
        while !kids.iter().all(|&(c, ..)| free(&slots, base + c)) {
            base += 1;
        }
        let end = base + kids.last().map_or(0, |k| k.0) + 1;
        if slots.len() < end + columns {
            slots.resize(end + columns, FREE);
        }
        slots[s].base = base as u32;
        for &(c, node, token) in &kids {
            slots[base + c] = Slot {
                base: 0,
                owner: s as u32,
                token,
            };
            queue.push_back((node, base + c));
        }
        while !free(&slots, first_free) {
            first_free += 1;
        }
    }
    slots
}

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

#[cfg(test)]
mod tests {
    //! Everything here is checked against the `tokenizers` crate itself: the split against its
    //! ByteLevel pre-tokenizer, the trainer against its BpeTrainer (the saved files must be
    //! identical) and the encoder against its encode, on random texts built to hit every
    //! branch of the GPT-2 pattern.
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
        0x27, 0x27, 0x27, 0x20, 0x20, 0x20, 0x73, 0x74, 0x6D, 0x64, 0x72, 0x65, 0x76, 0x6C, 0x9,
        0xA, 0xB, 0xC, 0xD, 0x85, 0xA0, 0x1680, 0x2000, 0x2028, 0x3000, 0x30, 0x39, 0xB2, 0xBC,
        0x41, 0xAA, 0xB5, 0x300, 0x2B, 0x0, 0x7F, 0x661, 0x16EE,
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

            let encoder =
                Encoder::new(&theirs.get_vocab(false), &merges_of(&theirs), false).unwrap();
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
            let mut texts: Vec<Vec<u32>> =
                (0..3000).map(|_| runs_text(&mut state, alphabet)).collect();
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
}
