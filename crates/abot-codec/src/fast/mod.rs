//! The FAST action tokenizer: orthonormal DCT-II along time, scaled and rounded coefficients,
//! one character per coefficient, and a byte-level BPE over the resulting text.
//!
//! Token ids match the reference processor (physical-intelligence/fast) bit for bit, and the
//! files it writes are the reference's transformers-4.x layout, so a tokenizer fitted by either
//! side loads in the other. Unlike the reference, decoding never turns a broken token sequence
//! into a silent all-zero action: [`FastTokenizer::decode`] names the chunk and the fault, and
//! [`FastTokenizer::decode_relaxed`] says which chunks it had to repair.
//!
//! Chunks are flat row-major `(N, T, D)` slices (the dimension index varies fastest).

use crate::bpe::{self, byte_level_chars, Encoder, Scratch};
use crate::error::{CodecError, Result};
use rayon::prelude::*;
use serde_json::{Map, Value};
use std::fmt;
use std::path::Path;
use tokenizers::Tokenizer;

mod io;
mod quantise;

use io::{
    as_integer, encoder_of, parse_bpe, piece_table, read_bpe, read_object, trained_tokenizer,
};
use quantise::{bad_code_point, check_scale, code_points, quantised, round_half_even, Dct};
#[cfg(test)]
mod tests;

/// `processor_class` of the reference processor, written to `processor_config.json`.
pub const PROCESSOR_CLASS: &str = "UniversalActionProcessor";

/// The reference's default `scale`.
pub const DEFAULT_SCALE: f64 = 10.0;

/// The reference's default `vocab_size`.
pub const DEFAULT_VOCAB_SIZE: usize = 1024;

/// Largest `vocab_size` accepted by [`FastTokenizer::fit`]: the code points `0..=vocab_size`
/// must all be Unicode scalars, and the surrogates start at U+D800.
pub const MAX_VOCAB_SIZE: usize = 0xD7FF;

/// The longest chunk (time steps) accepted.
pub const MAX_TIME_HORIZON: usize = 4096;

/// The most values (T·D) in one chunk.
pub const MAX_CHUNK_VALUES: usize = 1 << 20;

/// The reference trains with a "large" limit; the value only has to exceed any real token.
const MAX_TOKEN_LENGTH: usize = 10_000;

/// Below this many chunks a batch stays on the caller's thread: one chunk costs tens of µs, so
/// spreading a handful over the pool costs more than it saves.
const PAR_MIN_CHUNKS: usize = 32;

/// `f(i)` for every chunk index, in order; in parallel for large batches.
fn map_chunks<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    map_chunks_with(n, |(): &mut (), i| f(i))
}

/// What one thread reuses across the chunks it encodes.
#[derive(Default)]
struct EncodeScratch {
    bpe: Scratch,
    coeffs: Vec<f64>,
    cps: Vec<u32>,
}

/// [`map_chunks`] with scratch buffers `S` reused across the chunks one thread handles.
fn map_chunks_with<S: Default, T: Send>(n: usize, f: impl Fn(&mut S, usize) -> T + Sync) -> Vec<T> {
    if n >= PAR_MIN_CHUNKS && abot_kinematics::parallel::parallelism() {
        abot_kinematics::parallel::note_pool_used();
        (0..n).into_par_iter().map_init(S::default, &f).collect()
    } else {
        let mut scratch = S::default();
        (0..n).map(|i| f(&mut scratch, i)).collect()
    }
}

/// `f(i, out_i)` for every chunk, each writing its `width` values of one output buffer in place
/// (no per-chunk vectors to gather afterwards); in parallel for large batches.
fn fill_chunks<T: Send>(
    n: usize,
    width: usize,
    f: impl Fn(usize, &mut [f64]) -> T + Sync,
) -> (Vec<f64>, Vec<T>) {
    let mut out = vec![0.0; n * width];
    let results = if n >= PAR_MIN_CHUNKS && abot_kinematics::parallel::parallelism() {
        abot_kinematics::parallel::note_pool_used();
        out.par_chunks_mut(width)
            .enumerate()
            .map(|(i, o)| f(i, o))
            .collect()
    } else {
        out.chunks_mut(width)
            .enumerate()
            .map(|(i, o)| f(i, o))
            .collect()
    };
    (out, results)
}

/// The first error in chunk order, whatever the thread schedule, so messages are deterministic.
fn first_error<T>(results: Vec<Result<T>>) -> Result<Vec<T>> {
    results.into_iter().collect()
}

/// T·D, once T and D are known to be usable.
fn chunk_width(arg: &'static str, t: usize, d: usize) -> Result<usize> {
    if t == 0 || d == 0 {
        return Err(CodecError::Shape {
            arg,
            message: format!(
                "time_horizon and action_dim must be at least 1, got T = {t}, D = {d}"
            ),
        });
    }
    // The DCT matrix holds T² values and a chunk T·D: bound both so a wrong argument is an
    // error, not an attempt to allocate terabytes. Action chunks are tens to hundreds of steps.
    if t > MAX_TIME_HORIZON || t.saturating_mul(d) > MAX_CHUNK_VALUES {
        return Err(CodecError::Shape {
            arg,
            message: format!(
                "T = {t}, D = {d} is beyond this tokenizer's limits (T <= {MAX_TIME_HORIZON}, T·D <= {MAX_CHUNK_VALUES})"
            ),
        });
    }
    Ok(t * d)
}

/// The number of chunks in `len` values of chunks (T, D).
fn check_dims(arg: &'static str, len: usize, t: usize, d: usize) -> Result<usize> {
    let width = chunk_width(arg, t, d)?;
    if !len.is_multiple_of(width) {
        return Err(CodecError::Shape {
            arg,
            message: format!("{len} values do not split into chunks of T·D = {t}·{d}"),
        });
    }
    Ok(len / width)
}

/// Why one chunk's tokens do not decode (strict mode); the text is the error message.
#[derive(Debug, Clone, PartialEq)]
struct Fault(String);

/// A FAST tokenizer: scale, coefficient offset and a trained byte-level BPE.
#[derive(Clone)]
pub struct FastTokenizer {
    scale: f64,
    vocab_size: usize,
    min_token: i64,
    time_horizon: Option<usize>,
    action_dim: Option<usize>,
    bpe: Tokenizer,
    encoder: Encoder,
    pieces: Vec<Option<Box<[u8]>>>,
    /// The first 8 bytes of each piece, zero-padded.
    heads: Vec<[u8; 8]>,
}

impl fmt::Debug for FastTokenizer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FastTokenizer")
            .field("scale", &self.scale)
            .field("vocab_size", &self.vocab_size)
            .field("min_token", &self.min_token)
            .field("time_horizon", &self.time_horizon)
            .field("action_dim", &self.action_dim)
            .field("bpe_vocab", &self.pieces.len())
            .finish_non_exhaustive()
    }
}

impl FastTokenizer {
    /// Fits a tokenizer to `chunks` (N, T, D): `min_token` is the smallest rounded scaled
    /// coefficient, and the BPE is trained on every chunk's text exactly as the reference does.
    ///
    /// Errors: no chunks, T or D zero, a non-finite value (naming the chunk and element), a
    /// `scale` that is not positive and finite, `vocab_size` outside `1..=MAX_VOCAB_SIZE`, and a
    /// coefficient range `max − min` larger than `vocab_size`.
    pub fn fit(
        chunks: &[f64],
        time_horizon: usize,
        action_dim: usize,
        scale: f64,
        vocab_size: usize,
    ) -> Result<Self> {
        check_scale(scale)?;
        if vocab_size == 0 || vocab_size > MAX_VOCAB_SIZE {
            return Err(CodecError::Value {
                arg: "vocab_size",
                message: format!("must be in 1..={MAX_VOCAB_SIZE}, got {vocab_size}"),
            });
        }
        let (t, d) = (time_horizon, action_dim);
        let n = check_dims("chunks", chunks.len(), t, d)?;
        if n == 0 {
            return Err(CodecError::Shape {
                arg: "chunks",
                message: "fit needs at least one chunk, got none".into(),
            });
        }
        let dct = Dct::new(t);
        let coeffs = first_error(map_chunks(n, |i| {
            quantised(&dct, &chunks[i * t * d..(i + 1) * t * d], i, d, scale)
        }))?;
        let (lo, hi) = coeffs
            .iter()
            .flatten()
            .fold((i64::MAX, i64::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        let range = hi - lo;
        if range > vocab_size as i64 {
            return Err(CodecError::Value {
                arg: "vocab_size",
                message: format!(
                    "the rounded coefficients span {lo}..={hi}, a range of {range}, more than \
                     vocab_size = {vocab_size}; lower scale or raise vocab_size"
                ),
            });
        }
        // range ≤ vocab_size ≤ MAX_VOCAB_SIZE keeps every code point below the surrogates.
        let texts = first_error(map_chunks(n, |i| {
            code_points(&coeffs[i], lo).map_err(|(j, v)| bad_code_point(i, j, d, v))
        }))?;
        let trained = bpe::train(
            texts.iter().map(Vec::as_slice),
            range as u32 + 1,
            vocab_size,
            2,
            MAX_TOKEN_LENGTH,
        );
        let bpe = trained_tokenizer(&trained)?;
        Self::with_bpe(scale, vocab_size, lo, Some(t), Some(d), bpe)
    }

    fn with_bpe(
        scale: f64,
        vocab_size: usize,
        min_token: i64,
        time_horizon: Option<usize>,
        action_dim: Option<usize>,
        bpe: Tokenizer,
    ) -> Result<Self> {
        let encoder = encoder_of(&bpe)?;
        let pieces = piece_table(&bpe);
        let heads = pieces
            .iter()
            .map(|p| {
                let mut head = [0; 8];
                if let Some(p) = p {
                    let k = p.len().min(8);
                    head[..k].copy_from_slice(&p[..k]);
                }
                head
            })
            .collect();
        Ok(Self {
            scale,
            vocab_size,
            min_token,
            time_horizon,
            action_dim,
            bpe,
            encoder,
            pieces,
            heads,
        })
    }

    /// Token ids of every chunk of `chunks` (N, T, D), in the reference's order. Coefficients
    /// below the fitted range clamp to its lowest character (as the reference does).
    ///
    /// Errors: T or D zero, a non-finite value, and a coefficient so far above the fitted range
    /// that the vocabulary cannot spell it. The reference drops such bytes silently and returns
    /// ids that no longer decode; here the chunk and the coefficient are named instead.
    pub fn encode(
        &self,
        chunks: &[f64],
        time_horizon: usize,
        action_dim: usize,
    ) -> Result<Vec<Vec<u32>>> {
        let (t, d) = (time_horizon, action_dim);
        let n = check_dims("chunks", chunks.len(), t, d)?;
        let dct = Dct::new(t);
        first_error(map_chunks_with(n, |scratch: &mut EncodeScratch, i| {
            let x = &chunks[i * t * d..(i + 1) * t * d];
            let mut ids = Vec::with_capacity(t * d / 4);
            if self.text(&dct, x, d, scratch) {
                let EncodeScratch { bpe, cps, .. } = scratch;
                if self.encoder.encode(cps, bpe, &mut ids).is_ok() {
                    return Ok(ids);
                }
            }
            // Something is wrong with this chunk: the checked steps say what.
            let coeffs = quantised(&dct, x, i, d, self.scale)?;
            let cps = code_points(&coeffs, self.min_token)
                .map_err(|(j, v)| bad_code_point(i, j, d, v))?;
            ids.clear();
            self.encoder
                .encode(&cps, &mut scratch.bpe, &mut ids)
                .map_err(|bpe::Unspellable| self.unspellable(i, d, &coeffs))?;
            Ok(ids)
        }))
    }

    /// Actions (N, T, D) from the token ids of N chunks. Every chunk must decode to exactly
    /// T·D coefficients; ids outside the vocabulary (or negative) and byte sequences that are
    /// not UTF-8 are errors too, naming the chunk and the fault.
    pub fn decode(
        &self,
        tokens: &[impl AsRef<[i64]> + Sync],
        time_horizon: usize,
        action_dim: usize,
    ) -> Result<Vec<f64>> {
        let (t, d) = (time_horizon, action_dim);
        chunk_width("time_horizon", t, d)?;
        let dct = Dct::new(t);
        let (out, results) = fill_chunks(tokens.len(), t * d, |i, out| {
            self.decode_one(tokens[i].as_ref(), &dct, d, out)
                .map_err(|Fault(message)| CodecError::Decode { chunk: i, message })
        });
        first_error(results)?;
        Ok(out)
    }

    /// Like [`decode`](Self::decode) but repairs what it can instead of failing: unknown and
    /// negative ids and invalid UTF-8 bytes are skipped, and the coefficients are zero-padded or
    /// truncated to T·D. Returns the actions (N, T, D) and per chunk whether it decoded cleanly
    /// (`true` exactly where `decode` would succeed, with the same values).
    pub fn decode_relaxed(
        &self,
        tokens: &[impl AsRef<[i64]> + Sync],
        time_horizon: usize,
        action_dim: usize,
    ) -> Result<(Vec<f64>, Vec<bool>)> {
        let (t, d) = (time_horizon, action_dim);
        chunk_width("time_horizon", t, d)?;
        let dct = Dct::new(t);
        Ok(fill_chunks(tokens.len(), t * d, |i, out| {
            self.decode_lossy(tokens[i].as_ref(), &dct, d, out)
        }))
    }

    fn piece(&self, id: i64) -> Option<&[u8]> {
        let idx = usize::try_from(id).ok()?;
        self.pieces.get(idx)?.as_deref()
    }

    /// The pieces of `ids`, concatenated (ids without one are skipped), and the position of the
    /// first such id.
    fn bytes_of(&self, ids: &[i64]) -> (Vec<u8>, Option<usize>) {
        let mut total = 0;
        let mut unknown = None;
        for (j, &id) in ids.iter().enumerate() {
            match self.piece(id) {
                Some(p) => total += p.len(),
                None => unknown = unknown.or(Some(j)),
            }
        }
        let mut bytes = vec![0; total + 8];
        let mut pos = 0;
        for &id in ids {
            let Some(p) = self.piece(id) else { continue };
            if p.len() <= 8 {
                // One 8-byte store instead of a memcpy call per token; the next piece
                // overwrites whatever lies past this one's end.
                bytes[pos..pos + 8].copy_from_slice(&self.heads[id as usize]);
            } else {
                bytes[pos..pos + p.len()].copy_from_slice(p);
            }
            pos += p.len();
        }
        bytes.truncate(total);
        (bytes, unknown)
    }

    fn decode_one(&self, ids: &[i64], dct: &Dct, d: usize, out: &mut [f64]) -> Result<(), Fault> {
        let (bytes, unknown) = self.bytes_of(ids);
        if let Some(j) = unknown {
            let id = ids[j];
            return Err(Fault(if id < 0 {
                format!("id {id} at position {j} is negative")
            } else {
                format!(
                    "id {id} at position {j} is outside the vocabulary (0..{})",
                    self.pieces.len()
                )
            }));
        }
        let text = std::str::from_utf8(&bytes).map_err(|e| {
            let at = e.valid_up_to();
            let mut end = 0;
            let j = ids
                .iter()
                .position(|&id| {
                    end += self.piece(id).map_or(0, <[u8]>::len);
                    end > at
                })
                .unwrap_or(ids.len());
            Fault(format!(
                "the bytes of the tokens from position {j} on are not valid UTF-8 (byte {at} of \
                 {}); a token was lost, reordered or corrupted",
                bytes.len()
            ))
        })?;
        let found = self.reconstruct(text.chars(), dct, d, out);
        if found != out.len() {
            return Err(Fault(format!(
                "decodes to {found} coefficients, expected T·D = {}·{d} = {}",
                out.len() / d,
                out.len()
            )));
        }
        Ok(())
    }

    fn decode_lossy(&self, ids: &[i64], dct: &Dct, d: usize, out: &mut [f64]) -> bool {
        let (bytes, unknown) = self.bytes_of(ids);
        let mut utf8 = true;
        let chars = bytes.utf8_chunks().flat_map(|c| {
            utf8 &= c.invalid().is_empty();
            c.valid().chars()
        });
        let found = self.reconstruct(chars, dct, d, out);
        unknown.is_none() && utf8 && found == out.len()
    }

    /// Coefficient characters (missing ones are zero, extra ones ignored) → actions, as the
    /// reference: add `min_token`, divide by `scale`, inverse DCT. Returns how many characters
    /// there were.
    fn reconstruct(
        &self,
        chars: impl Iterator<Item = char>,
        dct: &Dct,
        d: usize,
        out: &mut [f64],
    ) -> usize {
        let mut coeffs = vec![0.0; out.len()];
        let mut found = 0;
        for ch in chars {
            if let Some(c) = coeffs.get_mut(found) {
                *c = (i64::from(u32::from(ch)) + self.min_token) as f64 / self.scale;
            }
            found += 1;
        }
        dct.inverse(&coeffs, d, out);
        found
    }

    /// The code points of chunk `x` into `scratch.cps`, in one pass without the checks'
    /// messages: `false` for a chunk that [`quantised`] or [`code_points`] would reject.
    fn text(&self, dct: &Dct, x: &[f64], d: usize, scratch: &mut EncodeScratch) -> bool {
        const EXACT: f64 = 9_007_199_254_740_992.0; // 2^53, as in `quantised`
        scratch.coeffs.resize(x.len(), 0.0);
        dct.forward(x, d, &mut scratch.coeffs);
        scratch.cps.resize(x.len(), 0);
        // No early exit, so that the loop vectorises; a bad chunk is rare and re-checked.
        // In floats, where the subtraction is exact for every value that passes, and the
        // cast is of a value clamped into u32's range: integer casts and saturating arithmetic
        // kept this loop from vectorising.
        let mut ok = true;
        let min = self.min_token as f64;
        for (cp, &c) in scratch.cps.iter_mut().zip(&scratch.coeffs) {
            let r = round_half_even(c * self.scale);
            let v = (r - min).clamp(0.0, 2_097_152.0);
            // False for NaN too, which is what non-finite input becomes.
            ok &= r.abs() <= EXACT && (v < 55_296.0 || (57_344.0..=1_114_111.0).contains(&v));
            // v is in [0, 2^21] (or NaN, which casts to 0 either way), so the signed cast,
            // one instruction, equals the unsigned one, which baseline x86-64 lacks.
            *cp = v as i32 as u32;
        }
        ok
    }

    fn unspellable(&self, chunk: usize, d: usize, coeffs: &[i64]) -> CodecError {
        let chars = byte_level_chars();
        let vocab = self.bpe.get_vocab(false);
        let known = |b: &u8| vocab.contains_key(chars[usize::from(*b)].encode_utf8(&mut [0; 4]));
        let first = code_points(coeffs, self.min_token).ok().and_then(|cps| {
            cps.iter().enumerate().find_map(|(j, &cp)| {
                let ch = char::from_u32(cp)?;
                let mut buf = [0; 4];
                let bytes = ch.encode_utf8(&mut buf).as_bytes();
                (!bytes.iter().all(known)).then_some((j, ch))
            })
        });
        let what = first.map_or_else(
            || "some rounded coefficients contain".to_owned(),
            |(j, ch)| {
                format!(
                    "rounded coefficient ({}, {}) = {} (character U+{:04X}) contains",
                    j / d,
                    j % d,
                    coeffs[j],
                    u32::from(ch)
                )
            },
        );
        CodecError::Value {
            arg: "chunks",
            message: format!(
                "chunk {chunk}: {what} a byte that the BPE never saw at fit, so it cannot be \
                 encoded (the reference drops such bytes silently and its tokens no longer \
                 decode); clip or renormalise the actions, or refit on data covering this range"
            ),
        }
    }

    /// Writes the reference's transformers-4.x layout into `dir` (created if missing):
    /// processor_config.json, tokenizer.json, tokenizer_config.json, special_tokens_map.json.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let file_err = |p: &Path, e: &dyn fmt::Display| CodecError::File {
            path: p.display().to_string(),
            message: e.to_string(),
        };
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, &e))?;
        let config = serde_json::to_string_pretty(&Value::Object(self.config_map()))
            .map_err(|e| file_err(dir, &e))?;
        let write = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).map_err(|e| file_err(&p, &e))
        };
        write("processor_config.json", &(config + "\n"))?;
        let tok_path = dir.join("tokenizer.json");
        self.bpe
            .save(&tok_path, true)
            .map_err(|e| file_err(&tok_path, &e))?;
        // What transformers 4.x writes for a PreTrainedTokenizerFast without special tokens.
        // model_max_length is its "unlimited" 1e30, an integer too large for serde_json.
        let tok_config = format!(
            "{{\n  \"added_tokens_decoder\": {{}},\n  \"clean_up_tokenization_spaces\": false,\n  \
             \"extra_special_tokens\": {{}},\n  \
             \"model_max_length\": 1000000000000000019884624838656,\n  \
             \"processor_class\": \"{PROCESSOR_CLASS}\",\n  \
             \"tokenizer_class\": \"PreTrainedTokenizerFast\"\n}}\n"
        );
        write("tokenizer_config.json", &tok_config)?;
        write("special_tokens_map.json", "{}\n")
    }

    /// Reads a tokenizer saved by [`save`](Self::save) or by the reference processor. The
    /// tokenizer may also sit in `bpe_tokenizer/` (the transformers ≥ 5 layout).
    /// tokenizer_config.json and special_tokens_map.json are optional, but must be JSON objects
    /// when present.
    ///
    /// Errors name the file: missing, unreadable, not JSON, a missing or invalid field, or a
    /// tokenizer that is not a byte-level BPE.
    pub fn load(dir: &Path) -> Result<Self> {
        let config_path = dir.join("processor_config.json");
        let config = read_object(&config_path)?;
        let mut tok_dir = dir.to_path_buf();
        if !dir.join("tokenizer.json").exists() && dir.join("bpe_tokenizer/tokenizer.json").exists()
        {
            tok_dir = dir.join("bpe_tokenizer");
        }
        let tok_path = tok_dir.join("tokenizer.json");
        let bpe = read_bpe(&tok_path)?;
        for name in ["tokenizer_config.json", "special_tokens_map.json"] {
            let p = tok_dir.join(name);
            if p.exists() {
                read_object(&p)?;
            }
        }
        Self::from_config(&config, &config_path.display().to_string(), bpe)
    }

    /// The processor_config.json fields.
    fn config_map(&self) -> Map<String, Value> {
        let mut config = Map::new();
        let opt = |v: Option<usize>| v.map_or(Value::Null, Value::from);
        config.insert("action_dim".into(), opt(self.action_dim));
        config.insert("min_token".into(), self.min_token.into());
        config.insert("processor_class".into(), PROCESSOR_CLASS.into());
        config.insert("scale".into(), self.scale.into());
        config.insert("time_horizon".into(), opt(self.time_horizon));
        config.insert("vocab_size".into(), self.vocab_size.into());
        config
    }

    /// The whole tokenizer as one JSON text (processor config and tokenizer.json), for pickling.
    pub fn to_state(&self) -> Result<String> {
        let state = serde_json::json!({
            "processor_config": Value::Object(self.config_map()),
            "tokenizer": self.tokenizer_json()?,
        });
        Ok(state.to_string())
    }

    /// The inverse of [`to_state`](Self::to_state), with the checks of [`load`](Self::load).
    pub fn from_state(text: &str) -> Result<Self> {
        let bad = |message: String| CodecError::File {
            path: "<state>".into(),
            message,
        };
        let state: Value = serde_json::from_str(text).map_err(|e| bad(format!("not JSON: {e}")))?;
        let config = state
            .get("processor_config")
            .and_then(Value::as_object)
            .ok_or_else(|| bad("missing processor_config".into()))?;
        let tokenizer = state
            .get("tokenizer")
            .and_then(Value::as_str)
            .ok_or_else(|| bad("missing tokenizer".into()))?;
        let bpe = parse_bpe(tokenizer.as_bytes(), "<state>")?;
        Self::from_config(config, "<state>", bpe)
    }

    /// A tokenizer from processor_config.json's fields and its BPE; `origin` names the config.
    fn from_config(config: &Map<String, Value>, origin: &str, bpe: Tokenizer) -> Result<Self> {
        let field_err = |message: String| CodecError::File {
            path: origin.to_owned(),
            message,
        };
        let scale = config
            .get("scale")
            .and_then(Value::as_f64)
            .ok_or_else(|| field_err("missing or non-numeric \"scale\"".into()))?;
        check_scale(scale).map_err(|e| field_err(e.to_string()))?;
        let vocab_size = config
            .get("vocab_size")
            .and_then(as_integer)
            .and_then(|v| usize::try_from(v).ok())
            .filter(|&v| v > 0 && v <= MAX_VOCAB_SIZE)
            .ok_or_else(|| {
                field_err(format!(
                    "missing or invalid \"vocab_size\" (an integer in 1..={MAX_VOCAB_SIZE})"
                ))
            })?;
        let min_token = config
            .get("min_token")
            .and_then(as_integer)
            .filter(|v| v.unsigned_abs() <= 1 << 53)
            .ok_or_else(|| {
                field_err(
                    "missing or invalid \"min_token\" (an integer of magnitude <= 2^53)".into(),
                )
            })?;
        let dim = |key: &str| -> Result<Option<usize>> {
            match config.get(key) {
                None | Some(Value::Null) => Ok(None),
                Some(v) => as_integer(v)
                    .and_then(|v| usize::try_from(v).ok())
                    .filter(|&v| v > 0)
                    .map(Some)
                    .ok_or_else(|| {
                        field_err(format!(
                            "\"{key}\" must be a positive integer or null, got {v}"
                        ))
                    }),
            }
        };
        let (time_horizon, action_dim) = (dim("time_horizon")?, dim("action_dim")?);
        Self::with_bpe(scale, vocab_size, min_token, time_horizon, action_dim, bpe)
            .map_err(|e| field_err(e.to_string()))
    }

    /// tokenizer.json as the reference writes it (pretty-printed).
    pub fn tokenizer_json(&self) -> Result<String> {
        self.bpe.to_string(true).map_err(|e| CodecError::Value {
            arg: "tokenizer",
            message: format!("cannot serialise: {e}"),
        })
    }

    /// The factor applied to the DCT coefficients before rounding.
    #[must_use]
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// The `vocab_size` asked for at fit (the BPE may hold one more entry, see facts.md § 3).
    #[must_use]
    pub fn vocab_size(&self) -> usize {
        self.vocab_size
    }

    /// The smallest rounded scaled coefficient seen at fit; character 0 stands for it.
    #[must_use]
    pub fn min_token(&self) -> i64 {
        self.min_token
    }

    /// T of the chunks seen at fit (`None` for a reference file that did not record it).
    #[must_use]
    pub fn time_horizon(&self) -> Option<usize> {
        self.time_horizon
    }

    /// D of the chunks seen at fit (`None` for a reference file that did not record it).
    #[must_use]
    pub fn action_dim(&self) -> Option<usize> {
        self.action_dim
    }

    /// Number of ids the BPE knows (valid ids are `0..bpe_vocab_size`).
    #[must_use]
    pub fn bpe_vocab_size(&self) -> usize {
        self.pieces.len()
    }
}
