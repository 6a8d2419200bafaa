//! Encoding pre-tokens with a trained BPE's merges.

use super::{
    byte_level_chars, pack, split, unpack, Arc, AtomicU64, BinaryHeap, Fast, HashMap, Relaxed,
    Reverse,
};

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
    pub(super) byte_ids: [u32; 256],
    /// The vocabulary's ids in increasing order. The encoder works on their indices here, so
    /// that the merges can sit in one small table indexed by the left symbol.
    pub(super) ids: Vec<u32>,
    /// Where the merges of left symbol `a` start in `pairs` (and `a + 1`'s, where they end).
    pub(super) first: Vec<u32>,
    /// (right, rank, merged) of each merge, by left symbol, then right; the rank of a pair
    /// listed twice is its last.
    pub(super) pairs: Vec<(u32, u32, u32)>,
    /// Symbols that start many merges (the zero coefficient's character above all) have a
    /// row of `dense` instead: per left symbol its row, or `u32::MAX`.
    pub(super) row: Vec<u32>,
    /// Rank by right symbol, one row per such left symbol (`u16::MAX`: no merge). Empty when
    /// the ranks do not fit in 16 bits.
    pub(super) dense: Vec<u16>,
    /// (left, right, merged) by rank (`u32::MAX` for ranks a later duplicate took over).
    pub(super) by_rank: Vec<(u32, u32, u32)>,
    /// Every merge that uses a token ranks after every merge that makes it — true of merges
    /// learned in order, and what the backtracking encoder needs: that undoing merges in
    /// falling rank takes a token apart in the reverse of the order BPE built it.
    pub(super) monotone: bool,
    /// With `ignore_merges`, whole pre-tokens found in the vocabulary (by their bytes).
    pub(super) whole: Option<Fast<Box<[u8]>, u32>>,
    /// The backtracking encoder, where the merges allow it (see [`Backtrack`]).
    pub(super) back: Option<Backtrack>,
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
    pub(super) bytes: Vec<u8>,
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
    pub(super) fn merge_bytes(
        &self,
        scratch: &mut Scratch,
        out: &mut Vec<u32>,
    ) -> Result<(), Unspellable> {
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
pub(super) struct Backtrack {
    /// Per byte its column in the trie (0: in no token).
    column: [u16; 256],
    /// Trie of the tokens' bytes as a double array: the child of the node in slot `s` by
    /// column `c` is slot `slots[s].base + c` if that slot's owner is `s`. A dense table
    /// (nodes × columns) was 2 MiB for a FAST vocabulary of 1,024 and missed the cache at
    /// every byte; this is a few tens of KiB.
    slots: Vec<Slot>,
    /// Per token: its length in bytes, the longest token that is a proper prefix of it
    /// (`u32::MAX`: none), and the merge that made it — (left, right, rank + 1), 0 for a byte.
    pub(super) len: Vec<u32>,
    shorter: Vec<u32>,
    made: Vec<(u32, u32, u32)>,
    /// Per pair of tokens two bits, filled as pairs come up: known, and whether the second
    /// follows the first. Shared by clones; empty for vocabularies above `MEMO_TOKENS`.
    pub(super) memo: Arc<[AtomicU64]>,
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
    pub(super) fn longest(&self, bytes: &[u8], pos: usize) -> u32 {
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
