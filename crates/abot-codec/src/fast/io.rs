//! tokenizer.json: the reference's byte-level BPE read, checked and written through the
//! `tokenizers` crate, and our encoder built from it.

use crate::bpe::{self, byte_level_chars, Encoder};
use crate::error::{CodecError, Result};
use serde_json::{Map, Value};
use std::path::Path;
use tokenizers::decoders::DecoderWrapper;
use tokenizers::models::bpe::BPE;
use tokenizers::models::ModelWrapper;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::PreTokenizerWrapper;
use tokenizers::Tokenizer;

/// What the ByteLevel decoder makes of each vocabulary entry: a token whose characters are all
/// byte-level characters becomes those bytes, any other token its own UTF-8 (as the decoder in
/// `tokenizers` does). Indexed by id; `None` for ids the vocabulary lacks.
pub(super) fn piece_table(bpe: &Tokenizer) -> Vec<Option<Box<[u8]>>> {
    let chars = byte_level_chars();
    let mut byte_of = std::collections::HashMap::with_capacity(256);
    for (b, c) in chars.iter().enumerate() {
        byte_of.insert(*c, b as u8);
    }
    let vocab = bpe.get_vocab(true);
    let len = vocab.values().max().map_or(0, |&m| m as usize + 1);
    let mut table = vec![None; len];
    for (token, id) in vocab {
        let mapped: Option<Vec<u8>> = token.chars().map(|c| byte_of.get(&c).copied()).collect();
        table[id as usize] = Some(
            mapped
                .unwrap_or_else(|| token.into_bytes())
                .into_boxed_slice(),
        );
    }
    table
}

/// The reference's tokenizer (`ByteLevelBPETokenizer` in `tokenizers`) around a BPE model.
pub(super) fn byte_level_bpe(model: BPE) -> Tokenizer {
    let mut tok = Tokenizer::new(model);
    tok.with_pre_tokenizer(Some(ByteLevel::new(false, true, true)));
    tok.with_decoder(Some(ByteLevel::default()));
    // ByteLevelBPETokenizer's post-processor keeps offsets untrimmed; ids do not depend on it,
    // but tokenizer.json then matches the reference's byte for byte.
    tok.with_post_processor(Some(ByteLevel::default().trim_offsets(false)));
    tok
}

pub(super) fn as_integer(v: &Value) -> Option<i64> {
    v.as_i64().or_else(|| {
        v.as_f64()
            .filter(|f| f.fract() == 0.0 && f.abs() < 9.0e15)
            .map(|f| f as i64)
    })
}

pub(super) fn read_object(path: &Path) -> Result<Map<String, Value>> {
    let err = |message: String| CodecError::File {
        path: path.display().to_string(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    match serde_json::from_str(&text) {
        Ok(Value::Object(map)) => Ok(map),
        Ok(_) => Err(err("expected a JSON object".into())),
        Err(e) => Err(err(format!("not valid JSON: {e}"))),
    }
}

/// Settings of a tokenizer.json that would change the ids without changing the types checked
/// in [`check_byte_level`]: FAST's BPE has none of them.
pub(super) fn check_plain_bpe(json: &Value) -> std::result::Result<(), String> {
    let set = |v: Option<&Value>| v.is_some_and(|v| !v.is_null() && v != &Value::Bool(false));
    if set(json.get("normalizer")) {
        return Err("has a normalizer; FAST's BPE has none".into());
    }
    if json
        .get("added_tokens")
        .and_then(Value::as_array)
        .is_some_and(|a| !a.is_empty())
    {
        return Err("has added tokens; FAST adds none".into());
    }
    let model = json.get("model");
    for key in [
        "dropout",
        "unk_token",
        "byte_fallback",
        "continuing_subword_prefix",
        "end_of_word_suffix",
    ] {
        if set(model.and_then(|m| m.get(key))) {
            return Err(format!("model.{key} is set; FAST's BPE leaves it unset"));
        }
    }
    Ok(())
}

pub(super) fn check_byte_level(bpe: &Tokenizer) -> std::result::Result<(), String> {
    if !matches!(bpe.get_model(), ModelWrapper::BPE(_)) {
        return Err("expected a BPE model, as FAST uses".into());
    }
    if !matches!(
        bpe.get_pre_tokenizer(),
        Some(PreTokenizerWrapper::ByteLevel(_))
    ) {
        return Err("expected a ByteLevel pre-tokenizer, as FAST uses".into());
    }
    if !matches!(bpe.get_decoder(), Some(DecoderWrapper::ByteLevel(_))) {
        return Err("expected a ByteLevel decoder, as FAST uses".into());
    }
    Ok(())
}

/// The tokenizer.json model of a BPE trained here, read back by `tokenizers` so that it is
/// saved exactly as the crate saves its own (a pair merged twice keeps its later rank).
pub(super) fn trained_tokenizer(trained: &bpe::Trained) -> Result<Tokenizer> {
    let vocab: Map<String, Value> = trained
        .vocab
        .iter()
        .enumerate()
        .map(|(i, t)| (t.clone(), Value::from(i)))
        .collect();
    let merges: Vec<Value> = trained
        .merges
        .iter()
        .map(|&(a, b)| {
            Value::from(vec![
                trained.vocab[a as usize].clone(),
                trained.vocab[b as usize].clone(),
            ])
        })
        .collect();
    let model = serde_json::json!({
        "type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": null,
        "end_of_word_suffix": null, "fuse_unk": false, "byte_fallback": false,
        "ignore_merges": false, "vocab": vocab, "merges": merges,
    });
    // The crate's deserialiser borrows strings, so it reads text, not a Value.
    let model: BPE = serde_json::from_str(&model.to_string()).map_err(|e| CodecError::Value {
        arg: "chunks",
        message: format!("BPE training produced an invalid model: {e}"),
    })?;
    Ok(byte_level_bpe(model))
}

/// Our encoder for a BPE read by `tokenizers`: its vocabulary, its merges in rank order (from
/// the crate's own serialisation, whichever merges format the file used) and `ignore_merges`.
pub(super) fn encoder_of(bpe: &Tokenizer) -> Result<Encoder> {
    let bad = |message: String| CodecError::Value {
        arg: "tokenizer",
        message,
    };
    let model = serde_json::to_value(bpe.get_model()).map_err(|e| bad(e.to_string()))?;
    let merges = model
        .get("merges")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("the BPE model has no merges list".into()))?
        .iter()
        .map(|m| match m {
            Value::Array(p) if p.len() == 2 => {
                Some((p[0].as_str()?.to_owned(), p[1].as_str()?.to_owned()))
            }
            Value::String(s) => s.split_once(' ').map(|(a, b)| (a.to_owned(), b.to_owned())),
            _ => None,
        })
        .collect::<Option<Vec<_>>>()
        .ok_or_else(|| bad("a merge is not a pair of tokens".into()))?;
    let ignore = model.get("ignore_merges").and_then(Value::as_bool) == Some(true);
    let vocab = bpe.get_vocab(false);
    Encoder::new(&vocab, &merges, ignore).map_err(bad)
}

/// Reads and checks a FAST tokenizer.json: byte-level BPE without the settings FAST never uses,
/// ids dense from 0.
pub(super) fn read_bpe(tok_path: &Path) -> Result<Tokenizer> {
    let bytes = std::fs::read(tok_path).map_err(|e| CodecError::File {
        path: tok_path.display().to_string(),
        message: e.to_string(),
    })?;
    parse_bpe(&bytes, &tok_path.display().to_string())
}

/// [`read_bpe`] on bytes already read; `origin` names them in errors.
pub(super) fn parse_bpe(bytes: &[u8], origin: &str) -> Result<Tokenizer> {
    let tok_path = std::path::Path::new(origin);
    let json: Value = serde_json::from_slice(bytes).map_err(|e| CodecError::File {
        path: tok_path.display().to_string(),
        message: format!("not JSON: {e}"),
    })?;
    check_plain_bpe(&json).map_err(|message| CodecError::File {
        path: tok_path.display().to_string(),
        message,
    })?;
    let bpe = Tokenizer::from_bytes(bytes).map_err(|e| CodecError::File {
        path: tok_path.display().to_string(),
        message: format!("not a valid tokenizers file: {e}"),
    })?;
    check_byte_level(&bpe).map_err(|message| CodecError::File {
        path: tok_path.display().to_string(),
        message,
    })?;
    // Ids must be 0..n without gaps: the decoding table is indexed by them.
    let vocab = bpe.get_vocab(true);
    let dense = vocab
        .values()
        .max()
        .is_none_or(|&m| m as usize + 1 == vocab.len());
    if !dense {
        return Err(CodecError::File {
            path: tok_path.display().to_string(),
            message: format!(
                "vocabulary ids are not 0..{} without gaps or duplicates",
                vocab.len()
            ),
        });
    }
    Ok(bpe)
}
