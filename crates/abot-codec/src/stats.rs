//! Normalisation statistics that pool exactly across episodes, workers and datasets.
//!
//! Count, mean, std (population, as lerobot), min and max merge exactly (Chan et al.'s pairwise
//! update). Quantiles come from a bounded-memory, mergeable histogram per dimension: 2¹⁶ bins
//! whose width is the smallest power of two that spans the data, anchored at multiples of the
//! width so that two histograms always re-bin onto a common grid without loss. A quantile is then
//! off by at most one bin width, ≤ 2·range/(2¹⁶ − 2) ≈ 3.1e-5 of the range — unlike lerobot's
//! count-weighted average of per-episode quantiles, which can be off by the whole range.

use crate::error::{CodecError, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Bins per histogram.
const BINS: usize = 1 << 16;
/// Rows per partial state in `update` (each costs a histogram per dimension, 256 KiB of `u32`,
/// and its merge). Fixed, so that results do not depend on the number of threads.
const CHUNK_ROWS: usize = 1 << 20;
/// Rows per block of `add_block`, read twice: 2,048 rows of 14 values stay in L2 between the reads.
const BLOCK_ROWS: usize = 2048;

/// A histogram count: `u32` while one chunk of at most `CHUNK_ROWS` rows is counted (half the
/// memory, so more of the histograms stay in cache: ≈ 20 % faster updates), `u64` once pooled.
trait Count:
    Copy + Default + PartialEq + std::ops::AddAssign + From<u8> + Into<u64> + std::fmt::Debug
{
}
impl Count for u32 {}
impl Count for u64 {}
const _: () = assert!(CHUNK_ROWS <= u32::MAX as usize);

/// One dimension's histogram: bin `j` counts values in `[(base + j)·width, (base + j + 1)·width)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(bound(
    serialize = "C: Count + Serialize",
    deserialize = "C: Count + Deserialize<'de>"
))]
struct Sketch<C = u64> {
    width: f64,
    base: f64,
    /// Sparse `(bin, count)` when serialised; dense while accumulating.
    #[serde(with = "sparse")]
    counts: Vec<C>,
}

mod sparse {
    use super::Count;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer, C: Count + Serialize>(
        counts: &[C],
        s: S,
    ) -> Result<S::Ok, S::Error> {
        let pairs: Vec<(usize, C)> = counts
            .iter()
            .copied()
            .enumerate()
            .filter(|&(_, c)| c != C::default())
            .collect();
        (counts.len(), pairs).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>, C: Count + Deserialize<'de>>(
        d: D,
    ) -> Result<Vec<C>, D::Error> {
        let (len, pairs): (usize, Vec<(usize, C)>) = Deserialize::deserialize(d)?;
        if len != super::BINS {
            return Err(serde::de::Error::custom(format!(
                "expected {} bins, got {len}",
                super::BINS
            )));
        }
        let mut counts = vec![C::default(); len];
        for (i, c) in pairs {
            *counts
                .get_mut(i)
                .ok_or_else(|| serde::de::Error::custom(format!("bin {i} out of range")))? = c;
        }
        Ok(counts)
    }
}

/// The smallest power of two `w` with `[floor(lo/w)·w, (floor(hi/w) + 1)·w)` within `BINS` bins.
fn width_for(lo: f64, hi: f64, at_least: f64) -> f64 {
    // No finer than the spacing of floats at this magnitude: then `x / w` stays below 2⁵³,
    // finite and exact.
    let resolution = lo.abs().max(hi.abs()) * f64::EPSILON;
    let mut w = at_least.max(f64::MIN_POSITIVE);
    while w < resolution {
        w *= 2.0;
    }
    if hi > lo {
        let need = (hi - lo) / (BINS as f64 - 2.0);
        while w < need {
            w *= 2.0;
        }
    }
    while (hi / w).floor() - (lo / w).floor() + 1.0 > BINS as f64 {
        w *= 2.0;
    }
    w
}

impl<C: Count> Sketch<C> {
    fn new(lo: f64, hi: f64) -> Self {
        let width = width_for(lo, hi, 0.0);
        Self {
            width,
            base: (lo / width).floor(),
            counts: vec![C::default(); BINS],
        }
    }

    fn covers(&self, lo: f64, hi: f64) -> bool {
        (lo / self.width).floor() >= self.base
            && (hi / self.width).floor() - self.base < BINS as f64
    }

    /// Re-bins onto a coarser (or equal) grid that also covers `[lo, hi]`. Exact: old bins nest
    /// inside new ones because both widths are powers of two and bases are multiples of them.
    fn widen(&mut self, lo: f64, hi: f64, at_least: f64) {
        let (lo, hi) = match self.occupied() {
            Some((old_lo, old_hi)) => (lo.min(old_lo), hi.max(old_hi)),
            None => (lo, hi),
        };
        let width = width_for(lo, hi, at_least.max(self.width));
        let base = (lo / width).floor();
        let mut counts = vec![C::default(); BINS];
        for (j, &c) in self
            .counts
            .iter()
            .enumerate()
            .filter(|(_, &c)| c != C::default())
        {
            let start = (self.base + j as f64) * self.width;
            counts[((start / width).floor() - base) as usize] += c;
        }
        *self = Self {
            width,
            base,
            counts,
        };
    }

    /// Makes the grid cover `[lo, hi]`, then returns `(1/width, base)` for [`Sketch::bin`].
    fn prepare(&mut self, lo: f64, hi: f64) -> (f64, f64) {
        if !self.covers(lo, hi) {
            self.widen(lo, hi, self.width);
        }
        // 1/width is a power of two too (widths stay far from the subnormal range), so the
        // product is as exact as the division.
        (1.0 / self.width, self.base)
    }

    /// The bin of `v`, a value within the grid that [`Sketch::prepare`] made.
    #[inline]
    fn bin((inv, base): (f64, f64), v: f64) -> usize {
        // `base` is an integer and `v·inv ≥ base`, so truncating the difference is the floor
        // of `v·inv` minus `base`. Through i64 the cast is one instruction; to usize it
        // saturates in several.
        ((v * inv - base) as i64).clamp(0, BINS as i64 - 1) as usize
    }

    /// Starts of the first and last non-empty bins: what a coarser grid must cover. (The
    /// whole grid spans up to twice the data; covering it would coarsen merges for nothing.)
    fn occupied(&self) -> Option<(f64, f64)> {
        let first = self.counts.iter().position(|&c| c != C::default())?;
        let last = self.counts.iter().rposition(|&c| c != C::default())?;
        Some((
            (self.base + first as f64) * self.width,
            (self.base + last as f64) * self.width,
        ))
    }

    fn merge<D: Count + Into<C>>(&mut self, other: &Sketch<D>) {
        let Some((other_lo, other_hi)) = other.occupied() else {
            return;
        };
        if other.width > self.width || !self.covers(other_lo, other_hi) {
            self.widen(other_lo, other_hi, other.width);
        }
        for (j, &c) in other
            .counts
            .iter()
            .enumerate()
            .filter(|(_, &c)| c != D::default())
        {
            let start = (other.base + j as f64) * other.width;
            self.counts[((start / self.width).floor() - self.base) as usize] += c.into();
        }
    }

    /// Estimate of the `k`-th smallest of `n` values (0-based): the bin holding it, spread
    /// evenly inside the bin, clamped to the exact extremes.
    fn order_stat(&self, k: u64, n: u64, min: f64, max: f64) -> f64 {
        if k == 0 {
            return min;
        }
        if k + 1 >= n {
            return max;
        }
        let mut seen = 0;
        for (j, c) in self.counts.iter().map(|&c| c.into()).enumerate() {
            if seen + c > k {
                let frac = ((k - seen) as f64 + 0.5) / c as f64;
                let v = (self.base + j as f64 + frac) * self.width;
                return v.clamp(min, max);
            }
            seen += c;
        }
        max
    }
}

/// One dimension's running statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(bound(
    serialize = "C: Count + Serialize",
    deserialize = "C: Count + Deserialize<'de>"
))]
struct Dim<C = u64> {
    count: u64,
    mean: f64,
    /// Sum of squared deviations from the mean.
    m2: f64,
    // An empty dimension's bounds are ±inf, which JSON writes as null.
    #[serde(deserialize_with = "or_inf")]
    min: f64,
    #[serde(deserialize_with = "or_neg_inf")]
    max: f64,
    sketch: Option<Sketch<C>>,
}

fn or_inf<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
}

fn or_neg_inf<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NEG_INFINITY))
}

impl<C: Count> Dim<C> {
    const EMPTY: Self = Self {
        count: 0,
        mean: 0.0,
        m2: 0.0,
        min: f64::INFINITY,
        max: f64::NEG_INFINITY,
        sketch: None,
    };

    fn merge_moments(&mut self, n: u64, mean: f64, m2: f64, min: f64, max: f64) {
        if n == 0 {
            return;
        }
        let total = self.count + n;
        let delta = mean - self.mean;
        let (na, nb, nt) = (self.count as f64, n as f64, total as f64);
        self.mean += delta * nb / nt;
        self.m2 += m2 + delta * delta * na * nb / nt;
        self.count = total;
        self.min = self.min.min(min);
        self.max = self.max.max(max);
    }

    fn merge<D: Count + Into<C>>(&mut self, other: &Dim<D>) {
        self.merge_moments(other.count, other.mean, other.m2, other.min, other.max);
        match (&mut self.sketch, &other.sketch) {
            (Some(a), Some(b)) => a.merge(b),
            (None, Some(b)) => {
                self.sketch = Some(Sketch {
                    width: b.width,
                    base: b.base,
                    counts: b.counts.iter().map(|&c| c.into()).collect(),
                });
            }
            _ => {}
        }
    }

    /// numpy's default ("linear") quantile.
    fn quantile(&self, q: f64) -> f64 {
        let Some(sketch) = &self.sketch else {
            return f64::NAN;
        };
        if self.count == 0 {
            return f64::NAN;
        }
        let h = (self.count - 1) as f64 * q;
        let k = h.floor();
        let lo = sketch.order_stat(k as u64, self.count, self.min, self.max);
        let frac = h - k;
        if frac == 0.0 {
            return lo;
        }
        let hi = sketch.order_stat(k as u64 + 1, self.count, self.min, self.max);
        lo + frac * (hi - lo)
    }
}

/// Adds rows `rows` of `x` to `dims` (one per value of a row), leaving out the values that
/// `keep(flat index, dimension)` rejects.
///
/// Row by row, with one accumulator per dimension: the dimensions are independent chains, so
/// the sums need no transposed copy to overlap. Two passes over the block (it is in cache):
/// the mean first, then the squared deviations, which keeps the variance accurate for data far
/// from zero, and the histogram.
fn add_block<C: Count>(
    dims: &mut [Dim<C>],
    x: &[f64],
    rows: std::ops::Range<usize>,
    keep: impl Fn(usize, usize) -> bool,
) {
    let d = dims.len();
    let block = &x[rows.start * d..rows.end * d];
    let first = rows.start * d;
    let mut n = vec![0_u64; d];
    let mut sum = vec![0.0; d];
    let mut lo = vec![f64::INFINITY; d];
    let mut hi = vec![f64::NEG_INFINITY; d];
    for (r, row) in block.chunks_exact(d).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            if keep(first + r * d + j, j) {
                n[j] += 1;
                sum[j] += v;
                // Values are finite here, so plain comparisons replace NaN-aware min/max.
                lo[j] = if v < lo[j] { v } else { lo[j] };
                hi[j] = if v > hi[j] { v } else { hi[j] };
            }
        }
    }
    let mean: Vec<f64> = sum
        .iter()
        .zip(&n)
        .map(|(&s, &k)| s / k.max(1) as f64)
        .collect();
    let mut grids = vec![(0.0, 0.0); d];
    let mut counts: Vec<&mut [C]> = Vec::with_capacity(d);
    for (j, dim) in dims.iter_mut().enumerate() {
        if n[j] == 0 {
            counts.push(&mut []);
            continue;
        }
        let sketch = dim.sketch.get_or_insert_with(|| Sketch::new(lo[j], hi[j]));
        grids[j] = sketch.prepare(lo[j], hi[j]);
        counts.push(&mut sketch.counts);
    }
    let mut m2 = vec![0.0; d];
    for (r, row) in block.chunks_exact(d).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            if keep(first + r * d + j, j) {
                m2[j] += (v - mean[j]) * (v - mean[j]);
                counts[j][Sketch::<C>::bin(grids[j], v)] += C::from(1);
            }
        }
    }
    drop(counts);
    for (j, dim) in dims.iter_mut().enumerate() {
        dim.merge_moments(n[j], mean[j], m2[j], lo[j], hi[j]);
    }
}

/// Values per parallel task of the finiteness check.
const FINITE_BLOCK: usize = 1 << 14;

/// Per-dimension statistics of a stream of `dim`-vectors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    levels: Vec<f64>,
    dims: Vec<Dim>,
    /// Loaded from a file without sketches: usable for normalisation, not for merging.
    #[serde(skip)]
    frozen: Option<Frozen>,
}

/// Statistics read back from lerobot-style keys (no sketch).
#[derive(Debug, Clone, PartialEq)]
struct Frozen {
    quantiles: Vec<Vec<f64>>,
}

/// The lerobot key of a quantile level: 0.01 → `q01`, 0.5 → `q50`, 0.999 → `q99.9`.
#[must_use]
pub fn quantile_key(level: f64) -> String {
    let pct = level * 100.0;
    if (pct - pct.round()).abs() < 1e-9 {
        format!("q{:02}", pct.round() as i64)
    } else {
        format!("q{}", (pct * 1e6).round() / 1e6)
    }
}

/// The first value that is not finite in a dimension that counted data, as an error message.
fn first_non_finite<'a>(
    count: &[u64],
    lists: impl Iterator<Item = (String, &'a Vec<f64>)>,
) -> Option<String> {
    for (key, values) in lists {
        if let Some(j) = (0..count.len()).find(|&j| count[j] > 0 && !values[j].is_finite()) {
            return Some(format!(
                "{key}[{j}] is not a finite number but count[{j}] is {}",
                count[j]
            ));
        }
    }
    None
}

/// The levels of the quantile keys in a stats object (`q50` → 0.5, `q99.9` → 0.999), ascending.
fn saved_levels(obj: &serde_json::Map<String, serde_json::Value>) -> Vec<f64> {
    let mut levels: Vec<f64> = obj
        .keys()
        .filter_map(|k| k.strip_prefix('q')?.parse::<f64>().ok())
        .filter(|pct| (0.0..=100.0).contains(pct))
        // Exact for the keys quantile_key writes (99.9 / 100 alone gives 0.9990000000000001).
        .map(|pct| (pct * 1e10).round() / 1e12)
        .collect();
    levels.sort_by(f64::total_cmp);
    levels
}

impl NormStats {
    /// Empty statistics over `dim` values per row, reporting the given quantile levels.
    pub fn new(dim: usize, quantiles: &[f64]) -> Result<Self> {
        if dim == 0 {
            return Err(CodecError::Value {
                arg: "dim",
                message: "must be at least 1".into(),
            });
        }
        if let Some(i) = quantiles.iter().position(|q| !(0.0..=1.0).contains(q)) {
            return Err(CodecError::Value {
                arg: "quantiles",
                message: format!("quantiles[{i}] = {} is not in [0, 1]", quantiles[i]),
            });
        }
        Ok(Self {
            levels: quantiles.to_vec(),
            dims: vec![Dim::EMPTY; dim],
            frozen: None,
        })
    }

    /// Values per row.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.dims.len()
    }

    /// Whether these statistics can still be updated and merged (false when they were read
    /// back without their quantile sketch).
    #[must_use]
    pub fn mergeable(&self) -> bool {
        self.frozen.is_none()
    }

    /// The quantile levels reported.
    #[must_use]
    pub fn levels(&self) -> &[f64] {
        &self.levels
    }

    fn mutable(&self, what: &str) -> Result<()> {
        match self.frozen {
            Some(_) => Err(CodecError::Value {
                arg: "self",
                message: format!("cannot {what}: these statistics were loaded without their quantile sketch (save with sketch=True to keep it)"),
            }),
            None => Ok(()),
        }
    }

    /// Adds `n` rows of `x` (row-major, `n·dim`). `mask` is `dim` values (per dimension) or
    /// `n·dim` (per value); `false` leaves a value out. NaN or inf is an error.
    pub fn update(&mut self, x: &[f64], mask: Option<&[bool]>) -> Result<()> {
        self.mutable("update")?;
        let d = self.dim();
        if !x.len().is_multiple_of(d) {
            return Err(CodecError::Shape {
                arg: "x",
                message: format!("{} values do not split into rows of {d}", x.len()),
            });
        }
        let n = x.len() / d;
        if let Some(m) = mask {
            if m.len() != d && m.len() != n * d {
                return Err(CodecError::Shape {
                    arg: "mask",
                    message: format!("expected {d} or {} values, got {}", n * d, m.len()),
                });
            }
        }
        let included = |i: usize| mask.is_none_or(|m| if m.len() == d { m[i % d] } else { m[i] });
        let first_bad = match mask {
            None => x
                .par_chunks(FINITE_BLOCK)
                .enumerate()
                .find_map_first(|(b, block)| {
                    crate::first_non_finite(block).map(|i| b * FINITE_BLOCK + i)
                }),
            Some(_) => (0..x.len()).find(|&i| included(i) && !x[i].is_finite()),
        };
        if let Some(at) = first_bad {
            return Err(CodecError::Value {
                arg: "x",
                message: format!(
                    "x[{}, {}] is {}; statistics need finite values",
                    at / d,
                    at % d,
                    x[at]
                ),
            });
        }
        // Rows are split into fixed chunks (one partial state each, merged in order, so the
        // result does not depend on the thread count) and read block by block.
        let partials: Vec<Vec<Dim<u32>>> = (0..n.div_ceil(CHUNK_ROWS).max(1))
            .into_par_iter()
            .map(|c| {
                let rows = c * CHUNK_ROWS..((c + 1) * CHUNK_ROWS).min(n);
                let mut dims = vec![Dim::<u32>::EMPTY; d];
                for start in rows.clone().step_by(BLOCK_ROWS) {
                    let block = start..(start + BLOCK_ROWS).min(rows.end);
                    match mask {
                        None => add_block(&mut dims, x, block, |_, _| true),
                        Some(m) if m.len() == d => add_block(&mut dims, x, block, |_, j| m[j]),
                        Some(m) => add_block(&mut dims, x, block, |i, _| m[i]),
                    }
                }
                dims
            })
            .collect();
        for part in &partials {
            for (a, b) in self.dims.iter_mut().zip(part) {
                a.merge(b);
            }
        }
        Ok(())
    }

    /// The statistics of both inputs pooled.
    pub fn merge(&self, other: &Self) -> Result<Self> {
        self.mutable("merge")?;
        other.mutable("merge")?;
        if self.dim() != other.dim() || self.levels != other.levels {
            return Err(CodecError::Value {
                arg: "other",
                message: format!(
                    "dim {} with quantiles {:?} cannot merge with dim {} with quantiles {:?}",
                    other.dim(),
                    other.levels,
                    self.dim(),
                    self.levels
                ),
            });
        }
        let mut out = self.clone();
        out.dims
            .par_iter_mut()
            .zip(&other.dims)
            .for_each(|(a, b)| a.merge(b));
        Ok(out)
    }

    /// Values counted per dimension.
    #[must_use]
    pub fn count(&self) -> Vec<u64> {
        self.dims.iter().map(|d| d.count).collect()
    }

    /// Mean per dimension (NaN where nothing was counted).
    #[must_use]
    pub fn mean(&self) -> Vec<f64> {
        self.dims
            .iter()
            .map(|d| if d.count == 0 { f64::NAN } else { d.mean })
            .collect()
    }

    /// Population standard deviation (ddof = 0) per dimension.
    #[must_use]
    pub fn std(&self) -> Vec<f64> {
        self.dims
            .iter()
            .map(|d| {
                if d.count == 0 {
                    f64::NAN
                } else {
                    (d.m2 / d.count as f64).max(0.0).sqrt()
                }
            })
            .collect()
    }

    /// Minimum per dimension.
    #[must_use]
    pub fn min(&self) -> Vec<f64> {
        self.dims
            .iter()
            .map(|d| if d.count == 0 { f64::NAN } else { d.min })
            .collect()
    }

    /// Maximum per dimension.
    #[must_use]
    pub fn max(&self) -> Vec<f64> {
        self.dims
            .iter()
            .map(|d| if d.count == 0 { f64::NAN } else { d.max })
            .collect()
    }

    /// Quantile at `levels()[k]` per dimension.
    #[must_use]
    pub fn quantile(&self, k: usize) -> Vec<f64> {
        match &self.frozen {
            Some(f) => f.quantiles[k].clone(),
            None => self
                .dims
                .iter()
                .map(|d| d.quantile(self.levels[k]))
                .collect(),
        }
    }

    /// The quantile for `level` if it is one of `levels()`.
    #[must_use]
    pub fn quantile_at(&self, level: f64) -> Option<Vec<f64>> {
        self.levels
            .iter()
            .position(|&l| (l - level).abs() < 1e-12)
            .map(|k| self.quantile(k))
    }

    /// lerobot's `stats.json` layout: `mean, std, min, max, count, q01, q99, ...` as lists per
    /// dimension; with `sketch`, also the state needed to merge later (key `abot_sketch`).
    pub fn to_json(&self, sketch: bool) -> Result<serde_json::Value> {
        let mut map = serde_json::Map::new();
        let list = |v: Vec<f64>| serde_json::Value::from(v);
        map.insert("mean".into(), list(self.mean()));
        map.insert("std".into(), list(self.std()));
        map.insert("min".into(), list(self.min()));
        map.insert("max".into(), list(self.max()));
        map.insert("count".into(), serde_json::Value::from(self.count()));
        for (k, &level) in self.levels.iter().enumerate() {
            map.insert(quantile_key(level), list(self.quantile(k)));
        }
        if sketch {
            self.mutable("save the sketch")?;
            let state = serde_json::to_value(self).map_err(|e| CodecError::Value {
                arg: "self",
                message: e.to_string(),
            })?;
            map.insert("abot_sketch".into(), state);
        }
        Ok(serde_json::Value::Object(map))
    }

    /// Reads [`NormStats::to_json`]'s layout. Without `abot_sketch` the result normalises but
    /// cannot be updated or merged. `quantiles` are the levels to read (`q01`, `q99`, ...), each
    /// required; `None` reads every quantile key the object holds, so nothing saved is lost.
    pub fn from_json(
        v: &serde_json::Value,
        quantiles: Option<&[f64]>,
        origin: &str,
    ) -> Result<Self> {
        let bad = |message: String| CodecError::File {
            path: origin.to_owned(),
            message,
        };
        let obj = v
            .as_object()
            .ok_or_else(|| bad("expected a JSON object of per-dimension lists".into()))?;
        if let Some(state) = obj.get("abot_sketch") {
            let s: Self = serde_json::from_value(state.clone())
                .map_err(|e| bad(format!("abot_sketch: {e}")))?;
            if s.dims.is_empty() {
                return Err(bad("abot_sketch: no dimensions".into()));
            }
            return Ok(s);
        }
        let floats = |key: &str| -> Result<Vec<f64>> {
            let arr = obj
                .get(key)
                .and_then(|x| x.as_array())
                .ok_or_else(|| bad(format!("missing list {key:?}")))?;
            arr.iter()
                .enumerate()
                .map(|(i, x)| {
                    // Dimensions with nothing counted (masked everywhere) are written as null.
                    if x.is_null() {
                        return Ok(f64::NAN);
                    }
                    x.as_f64()
                        .ok_or_else(|| bad(format!("{key}[{i}] is not a number")))
                })
                .collect()
        };
        let (mean, std, min, max) = (
            floats("mean")?,
            floats("std")?,
            floats("min")?,
            floats("max")?,
        );
        let count = floats("count")?;
        let d = mean.len();
        for (key, len) in [("std", std.len()), ("min", min.len()), ("max", max.len())] {
            if len != d {
                return Err(bad(format!("{key} has {len} values but mean has {d}")));
            }
        }
        if d == 0 {
            return Err(bad("no dimensions".into()));
        }
        let saved = if quantiles.is_none() {
            saved_levels(obj)
        } else {
            Vec::new()
        };
        let quantiles = quantiles.unwrap_or(&saved);
        let quantile_lists = quantiles
            .iter()
            .map(|&l| floats(&quantile_key(l)))
            .collect::<Result<Vec<_>>>()?;
        if let Some((k, q)) = quantile_lists
            .iter()
            .enumerate()
            .find(|(_, q)| q.len() != d)
        {
            return Err(bad(format!(
                "{} has {} values but mean has {d}",
                quantile_key(quantiles[k]),
                q.len()
            )));
        }
        // lerobot writes a single total count; ours is per dimension.
        let count: Vec<u64> = (0..d)
            .map(|j| *count.get(j).or(count.first()).unwrap_or(&0.0) as u64)
            .collect();
        let lists = [("mean", &mean), ("std", &std), ("min", &min), ("max", &max)];
        let named = quantiles
            .iter()
            .map(|&l| quantile_key(l))
            .collect::<Vec<_>>();
        let all = lists
            .into_iter()
            .map(|(k, v)| (k.to_owned(), v))
            .chain(named.into_iter().zip(quantile_lists.iter()));
        first_non_finite(&count, all).map_or(Ok(()), |m| Err(bad(m)))?;
        let dims = (0..d)
            .map(|j| Dim {
                count: count[j],
                mean: mean[j],
                m2: std[j] * std[j] * count[j] as f64,
                min: min[j],
                max: max[j],
                sketch: None,
            })
            .collect();
        Ok(Self {
            levels: quantiles.to_vec(),
            dims,
            frozen: Some(Frozen {
                quantiles: quantile_lists,
            }),
        })
    }
}

impl NormStats {
    /// [`NormStats::to_json`] as text: pretty-printed, but for a sketch (up to 2^16 bins per
    /// dimension, which indentation would triple in size).
    pub fn to_json_string(&self, sketch: bool) -> Result<String> {
        let value = self.to_json(sketch)?;
        let text = if sketch {
            serde_json::to_string(&value)
        } else {
            serde_json::to_string_pretty(&value)
        };
        text.map_err(|e| CodecError::Value {
            arg: "self",
            message: e.to_string(),
        })
    }

    /// [`NormStats::from_json`] from text; `origin` names it in errors.
    pub fn from_json_str(text: &str, quantiles: Option<&[f64]>, origin: &str) -> Result<Self> {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| CodecError::File {
            path: origin.to_owned(),
            message: format!("not valid JSON: {e}"),
        })?;
        Self::from_json(&v, quantiles, origin)
    }

    /// Writes [`NormStats::to_json`] to `path` (pretty-printed).
    pub fn save(&self, path: &std::path::Path, sketch: bool) -> Result<()> {
        let text = self.to_json_string(sketch)?;
        std::fs::write(path, text).map_err(|e| CodecError::File {
            path: path.display().to_string(),
            message: format!("cannot write: {e}"),
        })
    }

    /// Reads a file written by [`NormStats::save`] or lerobot's `stats.json` entry of a feature.
    pub fn load(path: &std::path::Path, quantiles: Option<&[f64]>) -> Result<Self> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| CodecError::File {
            path: name.clone(),
            message: format!("cannot read: {e}"),
        })?;
        Self::from_json_str(&text, quantiles, &name)
    }
}
