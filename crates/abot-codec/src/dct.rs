//! Orthonormal DCT-II that reproduces `scipy.fft.dct(x, type=2, norm="ortho")`
//! (float64) bit for bit.
//!
//! scipy runs the C++ pocketfft ("hdronly") library.  Its DCT-II (`T_dcst23`)
//! pre-processes the input, runs a *backward* (halfcomplex -> real) FFTPACK
//! transform (`rfftp` with the radb2/3/4/5/radbg passes), and post-processes
//! with cosine twiddles.  Rounding is only reproducible if every floating-point
//! operation happens in the same order with the same operands, so this module
//! mirrors pocketfft's data layout and expression order exactly; the code is
//! deliberately not "simplified" algebraically.  No FMA is used anywhere
//! (scipy's x86-64 build does not contract).
//!
//! Two values pocketfft computes in x87 `long double` (80-bit, 64-bit
//! significand) and then rounds to `double`: the twiddle angle `0.25L*pi/n`
//! and the normalisation `1/sqrtl(2N)`.  The double rounding changes the last
//! bit for many lengths, so both are emulated exactly with integer arithmetic.
//!
//! Coverage: every length for which pocketfft picks the FFTPACK plan.  For
//! lengths where it would switch to Bluestein (first ones: 191, 199, 211, ...)
//! [`Dct2::new`] returns `None`.

/// 64-bit significand of pi as an x87 `long double` literal: pi = M * 2^-62.
const PI_X87_MANTISSA: u64 = 0xC90F_DAA2_2168_C235;

// pocketfft's `long double` literals converted to double (checked: the
// intermediate 80-bit rounding does not change any of them).
const TAUI: f64 = 0.866_025_403_784_438_6; // sqrt(3)/2
const SQRT2: f64 = std::f64::consts::SQRT_2;
const TR11: f64 = 0.309_016_994_374_947_45; // cos(2pi/5)
const TI11: f64 = 0.951_056_516_295_153_5; // sin(2pi/5)
const TR12: f64 = -0.809_016_994_374_947_5; // cos(4pi/5)
const TI12: f64 = 0.587_785_252_292_473_1; // sin(4pi/5)

const LANES: usize = 4;

/// Four columns' values, operated on lane by lane (the compiler turns each operation into
/// vector instructions; no operation mixes lanes, so each lane rounds exactly as scalar code).
#[derive(Clone, Copy, Default)]
struct X4([f64; LANES]);

macro_rules! lanes {
    ($a:expr, $b:expr, $op:tt) => {
        X4([$a[0] $op $b[0], $a[1] $op $b[1], $a[2] $op $b[2], $a[3] $op $b[3]])
    };
}

impl std::ops::Add for X4 {
    type Output = X4;
    #[inline]
    fn add(self, o: X4) -> X4 {
        lanes!(self.0, o.0, +)
    }
}

impl std::ops::Sub for X4 {
    type Output = X4;
    #[inline]
    fn sub(self, o: X4) -> X4 {
        lanes!(self.0, o.0, -)
    }
}

impl std::ops::Mul<f64> for X4 {
    type Output = X4;
    #[inline]
    fn mul(self, s: f64) -> X4 {
        lanes!(self.0, [s; LANES], *)
    }
}

impl std::ops::Mul<X4> for f64 {
    type Output = X4;
    #[inline]
    fn mul(self, v: X4) -> X4 {
        lanes!([self; LANES], v.0, *)
    }
}

impl std::ops::AddAssign for X4 {
    #[inline]
    fn add_assign(&mut self, o: X4) {
        *self = *self + o;
    }
}

impl std::ops::MulAssign<f64> for X4 {
    #[inline]
    fn mul_assign(&mut self, s: f64) {
        *self = *self * s;
    }
}

/// Plan for an orthonormal DCT-II of length `n`.
pub struct Dct2 {
    n: usize,
    fft: RealFftBackward,
    /// cos(pi*(i+1)/(2n)) as produced by pocketfft's table for 4n.
    twiddle: Vec<f64>,
    /// 1/sqrt(2n), rounded as pocketfft's long-double code does.
    fct: f64,
}

impl Dct2 {
    /// Builds the plan; `None` for `n == 0` and for lengths that pocketfft
    /// transforms with Bluestein's algorithm (not reproduced here).
    pub fn new(n: usize) -> Option<Self> {
        if n == 0 || pocketfft_uses_bluestein(n) {
            return None;
        }
        let tw = SinCos2PiByN::new(4 * n);
        Some(Dct2 {
            n,
            fft: RealFftBackward::new(n),
            twiddle: (0..n).map(|i| tw.get(i + 1).0).collect(),
            fct: x87_inv_sqrt(2 * n as u64),
        })
    }

    /// `x` and `out` are (n, d) row-major (d varies fastest); `out` receives the
    /// orthonormal DCT-II along the n axis, independently for each column.
    pub fn forward(&self, x: &[f64], d: usize, out: &mut [f64]) {
        let n = self.n;
        assert_eq!(x.len(), n * d, "input must hold n*d values");
        assert_eq!(out.len(), n * d, "output must hold n*d values");
        let mut buf = vec![X4::default(); n];
        let mut scratch = vec![X4::default(); n];
        // Four columns at a time (the last group zero-padded): every operation is the same for
        // each column, and lane by lane it is the same IEEE operation as on one column.
        for col in (0..d).step_by(LANES) {
            let width = LANES.min(d - col);
            for (i, b) in buf.iter_mut().enumerate() {
                let row = &x[i * d + col..i * d + col + width];
                *b = X4(std::array::from_fn(|l| row.get(l).copied().unwrap_or(0.0)));
            }
            self.transform(&mut buf, &mut scratch);
            for (i, b) in buf.iter().enumerate() {
                for (o, &v) in out[i * d + col..i * d + col + width].iter_mut().zip(&b.0) {
                    *o = v;
                }
            }
        }
    }

    /// In-place DCT-II of one column (`T_dcst23::exec`, type 2, cosine, ortho).
    fn transform(&self, c: &mut [X4], scratch: &mut [X4]) {
        let n = self.n;
        let ns2 = n.div_ceil(2);
        let tw = &self.twiddle;
        c[0] *= 2.0;
        if n.is_multiple_of(2) {
            c[n - 1] *= 2.0;
        }
        let mut k = 1;
        while k + 1 < n {
            // MPINPLACE(c[k+1], c[k])
            let t = c[k + 1];
            c[k + 1] = t - c[k];
            c[k] += t;
            k += 2;
        }
        self.fft.exec(c, scratch, self.fct);
        for k in 1..ns2 {
            let kc = n - k;
            let t1 = tw[k - 1] * c[kc] + tw[kc - 1] * c[k];
            let t2 = tw[k - 1] * c[k] - tw[kc - 1] * c[kc];
            c[k] = 0.5 * (t1 + t2);
            c[kc] = 0.5 * (t1 - t2);
        }
        if n.is_multiple_of(2) {
            c[ns2] *= tw[ns2 - 1];
        }
        // `ortho` scaling of the DC term, written as pocketfft does (the
        // product is exact, so it equals FRAC_1_SQRT_2).
        c[0] *= SQRT2 * 0.5;
    }
}

// ---------------------------------------------------------------------------
// x87 long-double emulation
// ---------------------------------------------------------------------------

/// Exact 2^e as f64 (normal range only).
fn pow2(e: i32) -> f64 {
    assert!((-1022..=1023).contains(&e));
    f64::from_bits(((e + 1023) as u64) << 52)
}

/// Rounds the exact value num/den * 2^exp the way `double(long double(v))`
/// does on x86-64: round-to-nearest-even to a 64-bit significand, then again
/// to 53 bits.  This double rounding is what must be reproduced.
fn x87_ratio_to_f64(num: u128, den: u128, exp: i32) -> f64 {
    assert!(num > 0 && den > 0 && den < (1 << 64));
    let bits = |v: u128| 128 - v.leading_zeros() as i32;
    // Choose k so that q = floor(num*2^k/den) has exactly 64 bits.
    let mut k = 63 + bits(den) - bits(num);
    let div = |k: i32| -> (u128, u128) {
        let (a, b) = if k >= 0 {
            (num << k, den)
        } else {
            (num, den << -k)
        };
        (a / b, a % b)
    };
    let (mut q, mut r) = div(k);
    if q < (1 << 63) {
        k += 1;
        (q, r) = div(k);
    }
    let d = if k >= 0 { den } else { den << -k };
    if 2 * r > d || (2 * r == d && q & 1 == 1) {
        q += 1;
        if q == 1 << 64 {
            q = 1 << 63;
            k -= 1;
        }
    }
    // 64 -> 53 bits; the 64-bit value is exact now, so no sticky bit.
    let low = q & 0x7FF;
    let mut q53 = q >> 11;
    if low > 0x400 || (low == 0x400 && q53 & 1 == 1) {
        q53 += 1;
    }
    q53 as f64 * pow2(exp - k + 11)
}

/// `double(1/sqrtl((long double)m))`, i.e. pocketfft's ortho factor.
fn x87_inv_sqrt(m: u64) -> f64 {
    let m = u128::from(m);
    // Scale by 4^t so the square root has a 64-bit integer part S, then round
    // S to nearest (a square root is never exactly halfway between integers).
    let t = (128 - (128 - m.leading_zeros())) / 2;
    let v = m << (2 * t);
    let mut s = isqrt(v);
    if v - s * s > s {
        s += 1;
    }
    let mut t = t as i32;
    if s == 1 << 64 {
        s = 1 << 63;
        t += 1;
    }
    // sqrt(m) = s * 2^-t  =>  1/sqrt(m) = 2^t / s, rounded like long double.
    x87_ratio_to_f64(1, s, t)
}

fn isqrt(v: u128) -> u128 {
    let mut x = (v as f64).sqrt() as u128;
    while x.checked_mul(x).is_none_or(|sq| sq > v) {
        x -= 1;
    }
    while (x + 1).checked_mul(x + 1).is_some_and(|sq| sq <= v) {
        x += 1;
    }
    x
}

// ---------------------------------------------------------------------------
// Twiddle table (pocketfft `sincos_2pibyn`)
// ---------------------------------------------------------------------------

/// exp(2*pi*i*k/n) from two small tables whose product gives entry k; the
/// exact rounding depends on this two-level split, so it is kept as is.
struct SinCos2PiByN {
    n: usize,
    mask: usize,
    shift: u32,
    v1: Vec<(f64, f64)>,
    v2: Vec<(f64, f64)>,
}

impl SinCos2PiByN {
    fn new(n: usize) -> Self {
        let ang = x87_ratio_to_f64(u128::from(PI_X87_MANTISSA), n as u128, -64);
        let nval = n / 2 + 1;
        let mut shift = 1u32;
        while (1usize << shift) * (1usize << shift) < nval {
            shift += 1;
        }
        let mask = (1usize << shift) - 1;
        let entry = |x: usize| {
            if x == 0 {
                (1.0, 0.0)
            } else {
                Self::calc(x, n, ang)
            }
        };
        let v1 = (0..=mask).map(entry).collect();
        let v2 = (0..nval.div_ceil(mask + 1))
            .map(|i| entry(i * (mask + 1)))
            .collect();
        SinCos2PiByN {
            n,
            mask,
            shift,
            v1,
            v2,
        }
    }

    /// Octant reduction: sin/cos are only ever evaluated for angles in
    /// [0, pi/4], where `ang` = (pi/4)/n and x counts eighths of a turn.  The
    /// lower half-plane mirrors the upper one (negation is exact).
    fn calc(x: usize, n: usize, ang: f64) -> (f64, f64) {
        let cs = |v: usize| ((v as f64 * ang).cos(), (v as f64 * ang).sin());
        let x = x << 3;
        let (lower, x) = if x < 4 * n {
            (false, x)
        } else {
            (true, 8 * n - x)
        };
        let (re, im) = if x < 2 * n {
            if x < n {
                cs(x)
            } else {
                let (c, s) = cs(2 * n - x);
                (s, c)
            }
        } else {
            let x = x - 2 * n;
            if x < n {
                let (c, s) = cs(x);
                (-s, c)
            } else {
                let (c, s) = cs(2 * n - x);
                (-c, s)
            }
        };
        if lower {
            (re, -im)
        } else {
            (re, im)
        }
    }

    fn get(&self, idx: usize) -> (f64, f64) {
        let (idx, conj) = if 2 * idx <= self.n {
            (idx, false)
        } else {
            (self.n - idx, true)
        };
        let (ar, ai) = self.v1[idx & self.mask];
        let (br, bi) = self.v2[idx >> self.shift];
        let re = ar * br - ai * bi;
        let im = ar * bi + ai * br;
        (re, if conj { -im } else { im })
    }
}

// ---------------------------------------------------------------------------
// Plan selection (pocketfft `pocketfft_r` constructor)
// ---------------------------------------------------------------------------

/// Prime factors of n in ascending order, with multiplicity.
fn prime_factors(mut n: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut p = 2;
    while p * p <= n {
        while n.is_multiple_of(p) {
            out.push(p);
            n /= p;
        }
        p += 1;
    }
    if n > 1 {
        out.push(n);
    }
    out
}

/// pocketfft's `util::cost_guess`: sum of factors (large ones penalised) * n.
fn cost_guess(n: usize) -> f64 {
    let weight = |x: usize| if x <= 5 { x as f64 } else { 1.1 * x as f64 };
    prime_factors(n).into_iter().map(weight).sum::<f64>() * n as f64
}

/// pocketfft's `util::good_size_cmplx`: smallest 11-smooth number >= n.
fn good_size_cmplx(n: usize) -> usize {
    // 11-smooth numbers (powers of two among them) exist above every n.
    let mut m = n;
    while prime_factors(m).iter().any(|&p| p > 11) {
        m += 1;
    }
    m
}

/// The `pocketfft_r` constructor's choice between FFTPACK and Bluestein.
fn pocketfft_uses_bluestein(n: usize) -> bool {
    let lpf = if n < 50 {
        0
    } else {
        *prime_factors(n).last().unwrap()
    };
    if lpf * lpf <= n {
        return false;
    }
    let comp1 = 0.5 * cost_guess(n);
    let comp2 = 2.0 * cost_guess(good_size_cmplx(2 * n - 1)) * 1.5;
    comp2 < comp1
}

// ---------------------------------------------------------------------------
// Backward real FFT (pocketfft `rfftp`, r2hc = false)
// ---------------------------------------------------------------------------

struct Factor {
    ip: usize,
    /// Per-pass twiddles, (ip-1) rows of (ido-1) interleaved re/im values.
    tw: Vec<f64>,
    /// exp(2*pi*i*j/ip) table for the generic radix pass (ip > 5 only).
    tws: Vec<f64>,
}

struct RealFftBackward {
    n: usize,
    factors: Vec<Factor>,
}

impl RealFftBackward {
    fn new(n: usize) -> Self {
        // Factor order matters for rounding: 4s first, then one 2 swapped to
        // the front, then odd primes ascending.
        let mut ips = Vec::new();
        let mut len = n;
        while len.is_multiple_of(4) {
            ips.push(4);
            len /= 4;
        }
        if len.is_multiple_of(2) {
            len /= 2;
            ips.push(2);
            let last = ips.len() - 1;
            ips.swap(0, last);
        }
        let mut div = 3;
        while div * div <= len {
            while len.is_multiple_of(div) {
                ips.push(div);
                len /= div;
            }
            div += 2;
        }
        if len > 1 {
            ips.push(len);
        }
        if n == 1 {
            ips.clear();
        }

        let twid = SinCos2PiByN::new(n);
        let mut factors = Vec::with_capacity(ips.len());
        let mut l1 = 1;
        for (k, &ip) in ips.iter().enumerate() {
            let ido = n / (l1 * ip);
            let mut tw = Vec::new();
            if k + 1 < ips.len() {
                // The last factor always runs with ido == 1.
                tw = vec![0.0; (ip - 1) * (ido - 1)];
                for j in 1..ip {
                    for i in 1..=(ido - 1) / 2 {
                        let (re, im) = twid.get(j * l1 * i);
                        tw[(j - 1) * (ido - 1) + 2 * i - 2] = re;
                        tw[(j - 1) * (ido - 1) + 2 * i - 1] = im;
                    }
                }
            }
            let mut tws = Vec::new();
            if ip > 5 {
                tws = vec![0.0; 2 * ip];
                tws[0] = 1.0;
                let (mut i, mut ic) = (2, 2 * ip - 2);
                while i <= ic {
                    let (re, im) = twid.get(i / 2 * (n / ip));
                    tws[i] = re;
                    tws[i + 1] = im;
                    tws[ic] = re;
                    tws[ic + 1] = -im;
                    i += 2;
                    ic -= 2;
                }
            }
            factors.push(Factor { ip, tw, tws });
            l1 *= ip;
        }
        RealFftBackward { n, factors }
    }

    /// Halfcomplex -> real, result scaled by `fct`, left in `c`.
    fn exec(&self, c: &mut [X4], ch: &mut [X4], fct: f64) {
        let n = self.n;
        if n == 1 {
            c[0] *= fct;
            return;
        }
        let mut in_c = true;
        let mut l1 = 1;
        for f in &self.factors {
            let ido = n / (f.ip * l1);
            let (src, dst): (&mut [X4], &mut [X4]) = if in_c {
                (&mut *c, &mut *ch)
            } else {
                (&mut *ch, &mut *c)
            };
            match f.ip {
                4 => radb4(ido, l1, src, dst, &f.tw),
                2 => radb2(ido, l1, src, dst, &f.tw),
                3 => radb3(ido, l1, src, dst, &f.tw),
                5 => radb5(ido, l1, src, dst, &f.tw),
                ip => radbg(ido, ip, l1, src, dst, &f.tw, &f.tws),
            }
            in_c = !in_c;
            l1 *= f.ip;
        }
        // copy_and_norm: fct * value (commutative, so operand order is moot).
        if in_c {
            for v in c.iter_mut() {
                *v *= fct;
            }
        } else {
            c.iter_mut().zip(ch.iter()).for_each(|(v, &s)| *v = fct * s);
        }
    }
}

// Index helpers shared by the passes: input CC has layout (ido, cdim, l1) and
// output CH (ido, l1, cdim) -- the transposition FFTPACK performs per pass.
// MULPM(a, b, c, d, e, f) from pocketfft: a = c*e + d*f, b = c*f - d*e.

fn radb2(ido: usize, l1: usize, cc: &[X4], ch: &mut [X4], wa: &[f64]) {
    let cci = |a: usize, b: usize, c: usize| a + ido * (b + 2 * c);
    let chi = |a: usize, b: usize, c: usize| a + ido * (b + l1 * c);
    for k in 0..l1 {
        let (x, y) = (cc[cci(0, 0, k)], cc[cci(ido - 1, 1, k)]);
        ch[chi(0, k, 0)] = x + y;
        ch[chi(0, k, 1)] = x - y;
    }
    if ido.is_multiple_of(2) {
        for k in 0..l1 {
            ch[chi(ido - 1, k, 0)] = 2.0 * cc[cci(ido - 1, 0, k)];
            ch[chi(ido - 1, k, 1)] = -2.0 * cc[cci(0, 1, k)];
        }
    }
    if ido <= 2 {
        return;
    }
    for k in 0..l1 {
        for i in (2..ido).step_by(2) {
            let ic = ido - i;
            let tr2 = cc[cci(i - 1, 0, k)] - cc[cci(ic - 1, 1, k)];
            ch[chi(i - 1, k, 0)] = cc[cci(i - 1, 0, k)] + cc[cci(ic - 1, 1, k)];
            let ti2 = cc[cci(i, 0, k)] + cc[cci(ic, 1, k)];
            ch[chi(i, k, 0)] = cc[cci(i, 0, k)] - cc[cci(ic, 1, k)];
            let (wr, wi) = (wa[i - 2], wa[i - 1]);
            ch[chi(i, k, 1)] = wr * ti2 + wi * tr2;
            ch[chi(i - 1, k, 1)] = wr * tr2 - wi * ti2;
        }
    }
}

fn radb3(ido: usize, l1: usize, cc: &[X4], ch: &mut [X4], wa: &[f64]) {
    const TAUR: f64 = -0.5;
    let cci = |a: usize, b: usize, c: usize| a + ido * (b + 3 * c);
    let chi = |a: usize, b: usize, c: usize| a + ido * (b + l1 * c);
    let w = |x: usize, i: usize| wa[i + x * (ido - 1)];
    for k in 0..l1 {
        let tr2 = 2.0 * cc[cci(ido - 1, 1, k)];
        let cr2 = cc[cci(0, 0, k)] + TAUR * tr2;
        ch[chi(0, k, 0)] = cc[cci(0, 0, k)] + tr2;
        let ci3 = (2.0 * TAUI) * cc[cci(0, 2, k)];
        ch[chi(0, k, 2)] = cr2 + ci3;
        ch[chi(0, k, 1)] = cr2 - ci3;
    }
    if ido == 1 {
        return;
    }
    for k in 0..l1 {
        for i in (2..ido).step_by(2) {
            let ic = ido - i;
            let tr2 = cc[cci(i - 1, 2, k)] + cc[cci(ic - 1, 1, k)];
            let ti2 = cc[cci(i, 2, k)] - cc[cci(ic, 1, k)];
            let cr2 = cc[cci(i - 1, 0, k)] + TAUR * tr2;
            let ci2 = cc[cci(i, 0, k)] + TAUR * ti2;
            ch[chi(i - 1, k, 0)] = cc[cci(i - 1, 0, k)] + tr2;
            ch[chi(i, k, 0)] = cc[cci(i, 0, k)] + ti2;
            let cr3 = TAUI * (cc[cci(i - 1, 2, k)] - cc[cci(ic - 1, 1, k)]);
            let ci3 = TAUI * (cc[cci(i, 2, k)] + cc[cci(ic, 1, k)]);
            let (dr3, dr2) = (cr2 + ci3, cr2 - ci3);
            let (di2, di3) = (ci2 + cr3, ci2 - cr3);
            ch[chi(i, k, 1)] = w(0, i - 2) * di2 + w(0, i - 1) * dr2;
            ch[chi(i - 1, k, 1)] = w(0, i - 2) * dr2 - w(0, i - 1) * di2;
            ch[chi(i, k, 2)] = w(1, i - 2) * di3 + w(1, i - 1) * dr3;
            ch[chi(i - 1, k, 2)] = w(1, i - 2) * dr3 - w(1, i - 1) * di3;
        }
    }
}

fn radb4(ido: usize, l1: usize, cc: &[X4], ch: &mut [X4], wa: &[f64]) {
    let cci = |a: usize, b: usize, c: usize| a + ido * (b + 4 * c);
    let chi = |a: usize, b: usize, c: usize| a + ido * (b + l1 * c);
    let w = |x: usize, i: usize| wa[i + x * (ido - 1)];
    for k in 0..l1 {
        let (a, b) = (cc[cci(0, 0, k)], cc[cci(ido - 1, 3, k)]);
        let (tr2, tr1) = (a + b, a - b);
        let tr3 = 2.0 * cc[cci(ido - 1, 1, k)];
        let tr4 = 2.0 * cc[cci(0, 2, k)];
        ch[chi(0, k, 0)] = tr2 + tr3;
        ch[chi(0, k, 2)] = tr2 - tr3;
        ch[chi(0, k, 3)] = tr1 + tr4;
        ch[chi(0, k, 1)] = tr1 - tr4;
    }
    if ido.is_multiple_of(2) {
        for k in 0..l1 {
            let (a, b) = (cc[cci(0, 3, k)], cc[cci(0, 1, k)]);
            let (ti1, ti2) = (a + b, a - b);
            let (a, b) = (cc[cci(ido - 1, 0, k)], cc[cci(ido - 1, 2, k)]);
            let (tr2, tr1) = (a + b, a - b);
            ch[chi(ido - 1, k, 0)] = tr2 + tr2;
            ch[chi(ido - 1, k, 1)] = SQRT2 * (tr1 - ti1);
            ch[chi(ido - 1, k, 2)] = ti2 + ti2;
            ch[chi(ido - 1, k, 3)] = -SQRT2 * (tr1 + ti1);
        }
    }
    if ido <= 2 {
        return;
    }
    for k in 0..l1 {
        for i in (2..ido).step_by(2) {
            let ic = ido - i;
            let pm = |a: X4, b: X4| (a + b, a - b);
            let (tr2, tr1) = pm(cc[cci(i - 1, 0, k)], cc[cci(ic - 1, 3, k)]);
            let (ti1, ti2) = pm(cc[cci(i, 0, k)], cc[cci(ic, 3, k)]);
            let (tr4, ti3) = pm(cc[cci(i, 2, k)], cc[cci(ic, 1, k)]);
            let (tr3, ti4) = pm(cc[cci(i - 1, 2, k)], cc[cci(ic - 1, 1, k)]);
            let (ch0r, cr3) = pm(tr2, tr3);
            let (ch0i, ci3) = pm(ti2, ti3);
            ch[chi(i - 1, k, 0)] = ch0r;
            ch[chi(i, k, 0)] = ch0i;
            let (cr4, cr2) = pm(tr1, tr4);
            let (ci2, ci4) = pm(ti1, ti4);
            for (x, ci, cr) in [(0, ci2, cr2), (1, ci3, cr3), (2, ci4, cr4)] {
                ch[chi(i, k, x + 1)] = w(x, i - 2) * ci + w(x, i - 1) * cr;
                ch[chi(i - 1, k, x + 1)] = w(x, i - 2) * cr - w(x, i - 1) * ci;
            }
        }
    }
}

fn radb5(ido: usize, l1: usize, cc: &[X4], ch: &mut [X4], wa: &[f64]) {
    let cci = |a: usize, b: usize, c: usize| a + ido * (b + 5 * c);
    let chi = |a: usize, b: usize, c: usize| a + ido * (b + l1 * c);
    let w = |x: usize, i: usize| wa[i + x * (ido - 1)];
    for k in 0..l1 {
        let ti5 = cc[cci(0, 2, k)] + cc[cci(0, 2, k)];
        let ti4 = cc[cci(0, 4, k)] + cc[cci(0, 4, k)];
        let tr2 = cc[cci(ido - 1, 1, k)] + cc[cci(ido - 1, 1, k)];
        let tr3 = cc[cci(ido - 1, 3, k)] + cc[cci(ido - 1, 3, k)];
        let c0 = cc[cci(0, 0, k)];
        ch[chi(0, k, 0)] = c0 + tr2 + tr3;
        let cr2 = c0 + TR11 * tr2 + TR12 * tr3;
        let cr3 = c0 + TR12 * tr2 + TR11 * tr3;
        let ci5 = ti5 * TI11 + ti4 * TI12;
        let ci4 = ti5 * TI12 - ti4 * TI11;
        ch[chi(0, k, 4)] = cr2 + ci5;
        ch[chi(0, k, 1)] = cr2 - ci5;
        ch[chi(0, k, 3)] = cr3 + ci4;
        ch[chi(0, k, 2)] = cr3 - ci4;
    }
    if ido == 1 {
        return;
    }
    for k in 0..l1 {
        for i in (2..ido).step_by(2) {
            let ic = ido - i;
            let pm = |a: X4, b: X4| (a + b, a - b);
            let (tr2, tr5) = pm(cc[cci(i - 1, 2, k)], cc[cci(ic - 1, 1, k)]);
            let (ti5, ti2) = pm(cc[cci(i, 2, k)], cc[cci(ic, 1, k)]);
            let (tr3, tr4) = pm(cc[cci(i - 1, 4, k)], cc[cci(ic - 1, 3, k)]);
            let (ti4, ti3) = pm(cc[cci(i, 4, k)], cc[cci(ic, 3, k)]);
            let (c0r, c0i) = (cc[cci(i - 1, 0, k)], cc[cci(i, 0, k)]);
            ch[chi(i - 1, k, 0)] = c0r + tr2 + tr3;
            ch[chi(i, k, 0)] = c0i + ti2 + ti3;
            let cr2 = c0r + TR11 * tr2 + TR12 * tr3;
            let ci2 = c0i + TR11 * ti2 + TR12 * ti3;
            let cr3 = c0r + TR12 * tr2 + TR11 * tr3;
            let ci3 = c0i + TR12 * ti2 + TR11 * ti3;
            let (cr5, cr4) = (tr5 * TI11 + tr4 * TI12, tr5 * TI12 - tr4 * TI11);
            let (ci5, ci4) = (ti5 * TI11 + ti4 * TI12, ti5 * TI12 - ti4 * TI11);
            let (dr4, dr3) = pm(cr3, ci4);
            let (di3, di4) = pm(ci3, cr4);
            let (dr5, dr2) = pm(cr2, ci5);
            let (di2, di5) = pm(ci2, cr5);
            for (x, di, dr) in [(0, di2, dr2), (1, di3, dr3), (2, di4, dr4), (3, di5, dr5)] {
                ch[chi(i, k, x + 1)] = w(x, i - 2) * di + w(x, i - 1) * dr;
                ch[chi(i - 1, k, x + 1)] = w(x, i - 2) * dr - w(x, i - 1) * di;
            }
        }
    }
}

/// Generic odd-prime radix pass.  Uses `cc` as scratch, like pocketfft.
// Kept in one piece so that it can be read against pocketfft's radbg line by line.
#[allow(clippy::too_many_lines)]
fn radbg(
    ido: usize,
    ip: usize,
    l1: usize,
    cc: &mut [X4],
    ch: &mut [X4],
    wa: &[f64],
    csarr: &[f64],
) {
    let ipph = ip.div_ceil(2);
    let idl1 = ido * l1;
    let cci = |a: usize, b: usize, c: usize| a + ido * (b + ip * c); // CC
    let chi = |a: usize, b: usize, c: usize| a + ido * (b + l1 * c); // CH and C1
    let i2 = |a: usize, b: usize| a + idl1 * b; // C2 and CH2

    for k in 0..l1 {
        for i in 0..ido {
            ch[chi(i, k, 0)] = cc[cci(i, 0, k)];
        }
    }
    for j in 1..ipph {
        let (jc, j2) = (ip - j, 2 * j - 1);
        for k in 0..l1 {
            ch[chi(0, k, j)] = 2.0 * cc[cci(ido - 1, j2, k)];
            ch[chi(0, k, jc)] = 2.0 * cc[cci(0, j2 + 1, k)];
        }
    }
    if ido != 1 {
        for j in 1..ipph {
            let (jc, j2) = (ip - j, 2 * j - 1);
            for k in 0..l1 {
                for i in (1..=ido - 2).step_by(2) {
                    let ic = ido - i - 2;
                    let (a, b) = (cc[cci(i, j2 + 1, k)], cc[cci(ic, j2, k)]);
                    ch[chi(i, k, j)] = a + b;
                    ch[chi(i, k, jc)] = a - b;
                    let (a, b) = (cc[cci(i + 1, j2 + 1, k)], cc[cci(ic + 1, j2, k)]);
                    ch[chi(i + 1, k, j)] = a - b;
                    ch[chi(i + 1, k, jc)] = a + b;
                }
            }
        }
    }
    for l in 1..ipph {
        let lc = ip - l;
        for ik in 0..idl1 {
            cc[i2(ik, l)] =
                ch[i2(ik, 0)] + csarr[2 * l] * ch[i2(ik, 1)] + csarr[4 * l] * ch[i2(ik, 2)];
            cc[i2(ik, lc)] =
                csarr[2 * l + 1] * ch[i2(ik, ip - 1)] + csarr[4 * l + 1] * ch[i2(ik, ip - 2)];
        }
        // The accumulation is unrolled by 4, then 2, then 1 in pocketfft; the
        // grouping of the partial sums differs per unroll level, so it is kept.
        let mut iang = 2 * l;
        let mut next_angle = || {
            iang += l;
            if iang > ip {
                iang -= ip;
            }
            (csarr[2 * iang], csarr[2 * iang + 1])
        };
        let (mut j, mut jc) = (3, ip - 3);
        while j + 3 < ipph {
            let (ar1, ai1) = next_angle();
            let (ar2, ai2) = next_angle();
            let (ar3, ai3) = next_angle();
            let (ar4, ai4) = next_angle();
            for ik in 0..idl1 {
                cc[i2(ik, l)] += ar1 * ch[i2(ik, j)]
                    + ar2 * ch[i2(ik, j + 1)]
                    + ar3 * ch[i2(ik, j + 2)]
                    + ar4 * ch[i2(ik, j + 3)];
                cc[i2(ik, lc)] += ai1 * ch[i2(ik, jc)]
                    + ai2 * ch[i2(ik, jc - 1)]
                    + ai3 * ch[i2(ik, jc - 2)]
                    + ai4 * ch[i2(ik, jc - 3)];
            }
            j += 4;
            jc -= 4;
        }
        while j + 1 < ipph {
            let (ar1, ai1) = next_angle();
            let (ar2, ai2) = next_angle();
            for ik in 0..idl1 {
                cc[i2(ik, l)] += ar1 * ch[i2(ik, j)] + ar2 * ch[i2(ik, j + 1)];
                cc[i2(ik, lc)] += ai1 * ch[i2(ik, jc)] + ai2 * ch[i2(ik, jc - 1)];
            }
            j += 2;
            jc -= 2;
        }
        while j < ipph {
            let (ar, ai) = next_angle();
            for ik in 0..idl1 {
                cc[i2(ik, l)] += ar * ch[i2(ik, j)];
                cc[i2(ik, lc)] += ai * ch[i2(ik, jc)];
            }
            j += 1;
            jc -= 1;
        }
    }
    for j in 1..ipph {
        for ik in 0..idl1 {
            ch[i2(ik, 0)] += ch[i2(ik, j)];
        }
    }
    for j in 1..ipph {
        let jc = ip - j;
        for k in 0..l1 {
            let (a, b) = (cc[chi(0, k, j)], cc[chi(0, k, jc)]);
            ch[chi(0, k, jc)] = a + b;
            ch[chi(0, k, j)] = a - b;
        }
    }
    if ido == 1 {
        return;
    }
    for j in 1..ipph {
        let jc = ip - j;
        for k in 0..l1 {
            for i in (1..=ido - 2).step_by(2) {
                let (jr, ji) = (cc[chi(i, k, j)], cc[chi(i + 1, k, j)]);
                let (cr, ci) = (cc[chi(i, k, jc)], cc[chi(i + 1, k, jc)]);
                ch[chi(i, k, j)] = jr - ci;
                ch[chi(i, k, jc)] = jr + ci;
                ch[chi(i + 1, k, j)] = ji + cr;
                ch[chi(i + 1, k, jc)] = ji - cr;
            }
        }
    }
    for j in 1..ip {
        let is = (j - 1) * (ido - 1);
        for k in 0..l1 {
            for (m, i) in (1..=ido - 2).step_by(2).enumerate() {
                let idij = is + 2 * m;
                let (t1, t2) = (ch[chi(i, k, j)], ch[chi(i + 1, k, j)]);
                ch[chi(i, k, j)] = wa[idij] * t1 - wa[idij + 1] * t2;
                ch[chi(i + 1, k, j)] = wa[idij] * t2 + wa[idij + 1] * t1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::float_cmp)] // exact values are the point
    fn x87_constants() {
        // Reference values from numpy.longdouble (x87) on x86-64 Linux.
        assert_eq!(x87_inv_sqrt(2), std::f64::consts::FRAC_1_SQRT_2);
        assert_eq!(x87_inv_sqrt(4), 0.5);
    }

    #[test]
    fn matches_naive_dct() {
        for n in [1, 2, 3, 4, 5, 7, 11, 12, 13, 30, 49, 64, 77, 128] {
            let x: Vec<f64> = (0..n).map(|i| ((i * 7 + 3) % 11) as f64 - 5.0).collect();
            let mut out = vec![0.0; n];
            Dct2::new(n).unwrap().forward(&x, 1, &mut out);
            for (k, &o) in out.iter().enumerate() {
                let s: f64 = (0..n)
                    .map(|i| {
                        x[i] * (std::f64::consts::PI * k as f64 * (2 * i + 1) as f64
                            / (2 * n) as f64)
                            .cos()
                    })
                    .sum();
                let scale = if k == 0 {
                    (1.0 / n as f64).sqrt()
                } else {
                    (2.0 / n as f64).sqrt()
                };
                assert!((s * scale - o).abs() < 1e-9, "n={n} k={k}");
            }
        }
    }

    #[test]
    fn bluestein_lengths() {
        assert!(!(1..=190).any(pocketfft_uses_bluestein));
        assert!(pocketfft_uses_bluestein(191));
        assert!(!pocketfft_uses_bluestein(1000));
        // Count from a direct Python transcription of the C++ rule.
        assert_eq!(
            (1..=4000).filter(|&n| pocketfft_uses_bluestein(n)).count(),
            1267
        );
    }
}
