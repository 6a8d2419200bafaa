//! `abot_core.fast`: the FAST action tokenizer.

use crate::array::{fmt_shape, output, Input};
use crate::error::{codec_to_py, type_error, AbotError};
use abot_codec::fast::{FastTokenizer as CoreFast, MAX_VOCAB_SIZE};
use abot_codec::CodecError;
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyBytes, PyInt, PyList, PyString};
use std::path::PathBuf;

/// `(T, D)` of a chunk batch `(N, T, D)` (or of one chunk `(T, D)` where `single` allows it).
fn chunk_shape(x: &Input<'_>, single: bool) -> PyResult<(usize, usize)> {
    match *x.shape() {
        [_, t, d] => Ok((t, d)),
        [t, d] if single => Ok((t, d)),
        ref s => Err(AbotError::new_err(format!(
            "{}: expected shape {}, got {}",
            x.name,
            if single {
                "(N, T, D) or (T, D)"
            } else {
                "(N, T, D)"
            },
            fmt_shape(s)
        ))),
    }
}

fn at_least_one(arg: &'static str, v: i64) -> PyResult<usize> {
    usize::try_from(v)
        .ok()
        .filter(|&v| v >= 1)
        .ok_or_else(|| AbotError::new_err(format!("{arg}: must be at least 1, got {v}")))
}

fn path_arg(arg: &str, obj: &Bound<'_, PyAny>) -> PyResult<PathBuf> {
    obj.extract()
        .map_err(|_| type_error(arg, "expected a path (str or os.PathLike)"))
}

/// `tokens` as the ids of every row, one after another, and where each row ends: one buffer
/// for the batch, not one per row, because this part runs under the GIL. Any iterable of
/// iterables of ints is accepted (lists, tuples, integer arrays). Ints beyond 64 bits cannot be
/// ids: strict decoding reports them here; the relaxed mode marks them with a value that is
/// outside every vocabulary, so they are skipped.
fn extract_tokens(obj: &Bound<'_, PyAny>, strict: bool) -> PyResult<(Vec<i64>, Vec<usize>)> {
    let not_rows = || type_error("tokens", "expected a list of lists of int token ids");
    if obj.is_instance_of::<PyString>() || obj.is_instance_of::<PyBytes>() {
        return Err(not_rows());
    }
    // Sized once for a list of lists (a buffer that doubles as it fills copies itself).
    let total = obj.cast::<PyList>().map_or(0, |rows| {
        rows.iter()
            .map(|row| row.cast::<PyList>().map_or(0, PyListMethods::len))
            .sum()
    });
    let mut ids = Vec::with_capacity(total);
    let mut ends = Vec::with_capacity(obj.len().unwrap_or(0));
    for (i, row) in obj.try_iter().map_err(|_| not_rows())?.enumerate() {
        let row = row?;
        if row.is_instance_of::<PyString>() || row.is_instance_of::<PyBytes>() {
            return Err(not_rows());
        }
        // Lists (what encode returns) are read directly; any other iterable goes through
        // the iterator protocol.
        if let Ok(list) = row.cast::<PyList>() {
            for (j, item) in list.iter().enumerate() {
                ids.push(token_id(&item, i, j, strict)?);
            }
        } else {
            let items = row.try_iter().map_err(|_| {
                type_error(
                    "tokens",
                    format!(
                        "tokens[{i}] must be a list of ints, got {}",
                        type_name(&row)
                    ),
                )
            })?;
            for (j, item) in items.enumerate() {
                ids.push(token_id(&item?, i, j, strict)?);
            }
        }
        ends.push(ids.len());
    }
    Ok((ids, ends))
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map_or_else(|_| "?".into(), |n| n.to_string())
}

/// `tokens[i][j]` as an id.
#[inline]
fn token_id(item: &Bound<'_, PyAny>, i: usize, j: usize, strict: bool) -> PyResult<i64> {
    // An exact int (not bool, an int subclass: True as token id 1 is a bug, not an id).
    if item.is_exact_instance_of::<PyInt>() {
        if let Ok(v) = item.extract::<i64>() {
            return Ok(v);
        }
    }
    other_token_id(item, i, j, strict)
}

/// `token_id` for anything but an exact int that fits `i64`.
#[cold]
fn other_token_id(item: &Bound<'_, PyAny>, i: usize, j: usize, strict: bool) -> PyResult<i64> {
    if item.is_instance_of::<PyBool>() {
        return Err(type_error(
            "tokens",
            format!("tokens[{i}][{j}] must be an int token id, got bool"),
        ));
    }
    match item.extract::<i64>() {
        Ok(v) => Ok(v),
        Err(_) if item.is_instance_of::<PyInt>() => {
            if strict {
                Err(AbotError::new_err(format!(
                    "tokens[{i}]: id {item} at position {j} is outside the vocabulary"
                )))
            } else {
                Ok(i64::MIN)
            }
        }
        Err(_) => Err(type_error(
            "tokens",
            format!("tokens[{i}][{j}] must be an int, got {}", type_name(item)),
        )),
    }
}

/// A fitted FAST tokenizer. Immutable; safe to share between threads.
#[pyclass(frozen, module = "abot_core.fast")]
pub struct FastTokenizer {
    inner: CoreFast,
    /// The Python int of every id, made once: building encode's lists then takes a reference
    /// per token instead of allocating an int object (most ids are above CPython's small-int
    /// cache), the part of encode that runs with the GIL held.
    ints: Vec<Py<PyInt>>,
}

impl FastTokenizer {
    fn new(py: Python<'_>, inner: CoreFast) -> PyResult<Self> {
        let ints = (0..inner.bpe_vocab_size())
            .map(|i| Ok(i.into_pyobject(py)?.unbind()))
            .collect::<PyResult<_>>()?;
        Ok(Self { inner, ints })
    }
}

#[pymethods]
impl FastTokenizer {
    /// Fits ``min_token`` and the BPE to action chunks, as the reference's ``fit``.
    ///
    /// Args:
    ///     chunks: (N, T, D) float32 or float64, any strides (copied to float64).
    ///     scale: factor applied to the DCT coefficients before rounding.
    ///     vocab_size: BPE vocabulary size (the trained vocabulary may hold one more entry).
    ///
    /// Returns:
    ///     The tokenizer; ``time_horizon`` and ``action_dim`` record T and D.
    ///
    /// Raises:
    ///     AbotError: wrong shape, no chunks, NaN/inf (naming chunk and element), scale not
    ///         positive, or a coefficient range ``max − min`` above ``vocab_size``.
    ///     TypeError: an array of a non-float dtype.
    #[staticmethod]
    #[pyo3(signature = (chunks, scale = 10.0, vocab_size = 1024))]
    fn fit(
        py: Python<'_>,
        chunks: &Bound<'_, PyAny>,
        scale: f64,
        vocab_size: i64,
    ) -> PyResult<Self> {
        let vocab = usize::try_from(vocab_size)
            .ok()
            .filter(|v| (1..=MAX_VOCAB_SIZE).contains(v))
            .ok_or_else(|| {
                codec_to_py(CodecError::Value {
                    arg: "vocab_size",
                    message: format!("must be in 1..={MAX_VOCAB_SIZE}, got {vocab_size}"),
                })
            })?;
        let x = Input::extract("chunks", chunks)?;
        let (t, d) = chunk_shape(&x, false)?;
        let values = x.values()?;
        let inner = py
            .detach(|| CoreFast::fit(&values, t, d, scale, vocab))
            .map_err(codec_to_py)?;
        Self::new(py, inner)
    }

    /// Token ids of each chunk, in parallel without the GIL for large batches.
    ///
    /// Args:
    ///     chunks: (N, T, D) or one chunk (T, D), float32 or float64.
    ///
    /// Returns:
    ///     One list of ids per chunk (one list for a (T, D) input too).
    ///
    /// Raises:
    ///     AbotError: wrong shape, NaN/inf, or coefficients the vocabulary cannot spell (the
    ///         reference drops their bytes silently; here the chunk is named).
    ///     TypeError: an array of a non-float dtype.
    fn encode<'py>(
        &self,
        py: Python<'py>,
        chunks: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyList>> {
        let x = Input::extract("chunks", chunks)?;
        let (t, d) = chunk_shape(&x, true)?;
        let values = x.values()?;
        let rows = py
            .detach(|| self.inner.encode(&values, t, d))
            .map_err(codec_to_py)?;
        let row =
            |ids: Vec<u32>| PyList::new(py, ids.iter().map(|&i| self.ints[i as usize].bind(py)));
        PyList::new(py, rows.into_iter().map(row).collect::<PyResult<Vec<_>>>()?)
    }

    /// Actions from token ids (the inverse DCT of the decoded coefficients).
    ///
    /// Args:
    ///     tokens: one sequence of int ids per chunk (lists, tuples or int arrays).
    ///     time_horizon: T of every chunk (the tokens do not carry it).
    ///     action_dim: D of every chunk.
    ///     strict: raise on the first chunk that does not decode (default); with False,
    ///         skip unknown ids and invalid bytes, zero-pad or truncate to T·D instead.
    ///
    /// Returns:
    ///     Strict: actions (N, T, D) float64. Relaxed: ``(actions, valid)`` with ``valid``
    ///     (N,) bool, True exactly where strict decoding succeeds (with the same values).
    ///
    /// Raises:
    ///     AbotError: T or D below 1; strict only: a chunk whose ids are negative or outside
    ///         the vocabulary, whose bytes are not UTF-8, or that decodes to other than T·D
    ///         coefficients (the message names the chunk and the fault).
    ///     TypeError: tokens that are not sequences of ints.
    #[pyo3(signature = (tokens, time_horizon, action_dim, *, strict = true))]
    fn decode<'py>(
        &self,
        py: Python<'py>,
        tokens: &Bound<'py, PyAny>,
        time_horizon: i64,
        action_dim: i64,
        strict: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let t = at_least_one("time_horizon", time_horizon)?;
        let d = at_least_one("action_dim", action_dim)?;
        let (ids, ends) = extract_tokens(tokens, strict)?;
        let rows: Vec<&[i64]> = std::iter::once(0)
            .chain(ends.iter().copied())
            .zip(&ends)
            .map(|(start, &end)| &ids[start..end])
            .collect();
        let shape = [rows.len(), t, d];
        if strict {
            let out = py
                .detach(|| self.inner.decode(&rows, t, d))
                .map_err(codec_to_py)?;
            output(py, out, &shape, false)
        } else {
            let (out, valid) = py
                .detach(|| self.inner.decode_relaxed(&rows, t, d))
                .map_err(codec_to_py)?;
            let actions = output(py, out, &shape, false)?;
            let valid = valid.into_pyarray(py).into_any();
            Ok((actions, valid).into_pyobject(py)?.into_any())
        }
    }

    /// Writes processor_config.json, tokenizer.json, tokenizer_config.json and
    /// special_tokens_map.json (the reference's layout) into ``directory``, creating it.
    ///
    /// Raises:
    ///     AbotError: a file that cannot be written (naming it).
    fn save(&self, py: Python<'_>, directory: &Bound<'_, PyAny>) -> PyResult<()> {
        let dir = path_arg("directory", directory)?;
        py.detach(|| self.inner.save(&dir)).map_err(codec_to_py)
    }

    /// Reads a tokenizer saved by :meth:`save` or by the reference processor; the tokenizer
    /// files may also sit in ``bpe_tokenizer/`` (the transformers ≥ 5 layout).
    ///
    /// Raises:
    ///     AbotError: a missing, unreadable or corrupt file, a missing or invalid field, or a
    ///         tokenizer that is not a byte-level BPE; the message names the file.
    #[staticmethod]
    fn load(py: Python<'_>, directory: &Bound<'_, PyAny>) -> PyResult<Self> {
        let dir = path_arg("directory", directory)?;
        let inner = py.detach(|| CoreFast::load(&dir)).map_err(codec_to_py)?;
        Self::new(py, inner)
    }

    /// The factor applied to DCT coefficients before rounding.
    #[getter]
    fn scale(&self) -> f64 {
        self.inner.scale()
    }

    /// The vocabulary size asked for at fit.
    #[getter]
    fn vocab_size(&self) -> usize {
        self.inner.vocab_size()
    }

    /// The smallest rounded scaled coefficient seen at fit (character 0 stands for it).
    #[getter]
    fn min_token(&self) -> i64 {
        self.inner.min_token()
    }

    /// T of the chunks seen at fit; None for a reference file that did not record it.
    #[getter]
    fn time_horizon(&self) -> Option<usize> {
        self.inner.time_horizon()
    }

    /// D of the chunks seen at fit; None for a reference file that did not record it.
    #[getter]
    fn action_dim(&self) -> Option<usize> {
        self.inner.action_dim()
    }

    /// Number of ids the BPE knows: valid ids are ``0 .. bpe_vocab_size - 1``.
    #[getter]
    fn bpe_vocab_size(&self) -> usize {
        self.inner.bpe_vocab_size()
    }

    /// Pickling (spawned DataLoader workers): the tokenizer as one JSON text.
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, (String,))> {
        let state = slf.borrow().inner.to_state().map_err(codec_to_py)?;
        Ok((slf.get_type().getattr("_from_state")?, (state,)))
    }

    #[staticmethod]
    fn _from_state(py: Python<'_>, state: &str) -> PyResult<Self> {
        Self::new(py, CoreFast::from_state(state).map_err(codec_to_py)?)
    }

    fn __repr__(&self) -> String {
        let opt = |v: Option<usize>| v.map_or_else(|| "None".into(), |v| v.to_string());
        format!(
            "FastTokenizer(scale={:?}, vocab_size={}, min_token={}, time_horizon={}, \
             action_dim={})",
            self.inner.scale(),
            self.inner.vocab_size(),
            self.inner.min_token(),
            opt(self.inner.time_horizon()),
            opt(self.inner.action_dim())
        )
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<FastTokenizer>()?;
    Ok(())
}
