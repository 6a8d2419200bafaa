//! FAST's byte-level BPE — the GPT-2 pre-tokenizer split, encoding and training — giving
//! exactly what the `tokenizers` crate gives for FAST's configuration (ByteLevel pre-tokenizer
//! with the GPT-2 regex, a BPE without unk token, dropout, prefixes or byte fallback, the
//! BpeTrainer with min_frequency 2), only faster: no offsets, no per-token strings, no regex
//! engine per call, no parallel bookkeeping for sets of a few words. The `tokenizers` crate
//! still reads and writes tokenizer.json, and the tests compare ids, vocabularies and merges
//! with it (and, in Python, with the `tokenizers` package).

mod encode;
mod pretokenize;
#[cfg(test)]
mod tests;
mod train;

pub(crate) use encode::{Encoder, Scratch, Unspellable};
pub(crate) use pretokenize::{byte_level_chars, split};
pub(crate) use train::{train, Trained};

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
