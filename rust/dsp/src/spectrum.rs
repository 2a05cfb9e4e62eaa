//! STFT frames, sparse filterbanks, log compression and per-bin normalisation.

use std::sync::Arc;

use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

use crate::error::{DspError, Result};

/// Mel scale used to place the triangle edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MelScale {
    Htk,
    Slaney,
}

/// The sparse matrix applied to each power frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Filterbank {
    /// Triangular mel filters built in Hz, as librosa and torchaudio do.
    Mel {
        n_mels: usize,
        f_min: f64,
        f_max: f64,
        scale: MelScale,
        /// Slaney area normalisation (each triangle times 2 / bandwidth).
        slaney_norm: bool,
    },
    /// AVID's pooling: keep bin 0 and average bins 1..n_fft/2 in adjacent pairs.
    AvidPairs,
}

/// How band power becomes a feature.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Compression {
    /// `10 log10(max(amin, p)) - 10 log10(max(amin, reference))`, then, over the whole window,
    /// clamped from below at `max - top_db`.
    Db {
        amin: f32,
        reference: f32,
        top_db: Option<f32>,
    },
    /// Natural log of `p + eps` (BYOL-A).
    Ln { eps: f32 },
}

/// Everything that defines the spectrogram of a window of model-rate samples.
#[derive(Debug, Clone, PartialEq)]
pub struct SpecConfig {
    pub sample_rate: u32,
    pub n_fft: usize,
    pub win_length: usize,
    pub hop: usize,
    /// Frames per window (T).
    pub n_frames: usize,
    /// Centred frames over a fixed window of `window_samples` (AVID), padded at both ends;
    /// otherwise frames sit on the absolute sample grid and the window is the last T of them.
    pub center: bool,
    /// Reflect padding (true) or zeros, for centred frames.
    pub reflect: bool,
    /// Samples per window for centred frames (ignored otherwise).
    pub window_samples: usize,
    pub filterbank: Filterbank,
    pub compression: Compression,
    /// Per-bin (mean, std); features become (x - mean) / (std + norm_eps).
    pub norm: Option<(Vec<f32>, Vec<f32>)>,
    pub norm_eps: f32,
}

impl SpecConfig {
    /// The `paper16k` preset (`FrontendConfig.preset("paper16k")` on the Python side): 16 kHz,
    /// 1024-point frames every 160 samples, 200 frames, 128 HTK mel bands to 8 kHz, dB with
    /// `top_db` 100, no normalisation.
    pub fn paper16k() -> SpecConfig {
        SpecConfig {
            sample_rate: 16000,
            n_fft: 1024,
            win_length: 1024,
            hop: 160,
            n_frames: 200,
            center: false,
            reflect: true,
            window_samples: 0,
            filterbank: Filterbank::Mel {
                n_mels: 128,
                f_min: 0.0,
                f_max: 8000.0,
                scale: MelScale::Htk,
                slaney_norm: false,
            },
            compression: Compression::Db {
                amin: 1e-10,
                reference: 1.0,
                top_db: Some(100.0),
            },
            norm: None,
            norm_eps: 0.0,
        }
    }

    /// Number of feature bins (F).
    pub fn n_bins(&self) -> usize {
        match &self.filterbank {
            Filterbank::Mel { n_mels, .. } => *n_mels,
            Filterbank::AvidPairs => self.n_fft / 4 + 1,
        }
    }

    /// Model-rate samples a window covers.
    pub fn span(&self) -> usize {
        if self.center {
            self.window_samples
        } else {
            (self.n_frames - 1) * self.hop + self.n_fft
        }
    }

    /// Checks every field; the message names the field and its value.
    pub fn validate(&self) -> Result<()> {
        let v = |m: String| Err(DspError::value(m));
        if self.sample_rate == 0 {
            return v("model_rate_hz=0: must be positive".into());
        }
        if self.n_fft < 2 || !self.n_fft.is_multiple_of(2) || self.n_fft > 1 << 16 {
            return v(format!("n_fft={}: must be even, in 2..=65536", self.n_fft));
        }
        if self.win_length == 0 || self.win_length > self.n_fft {
            return v(format!(
                "win_length={}: must be in 1..=n_fft ({}); a window longer than n_fft is impossible",
                self.win_length, self.n_fft
            ));
        }
        if self.hop == 0 {
            return v("hop_length=0: must be positive".into());
        }
        if self.n_frames == 0 || self.n_frames > 100_000 {
            return v(format!("n_frames={}: must be in 1..=100000", self.n_frames));
        }
        if self.center {
            let pad = self.n_fft / 2;
            if self.window_samples <= pad || self.window_samples > 1 << 26 {
                return v(format!(
                    "window_samples={}: a centred window must be longer than n_fft/2 ({pad})",
                    self.window_samples
                ));
            }
            let avail = 1 + self.window_samples / self.hop;
            if self.n_frames > avail {
                return v(format!(
                    "n_frames={}: a centred window of {} samples at hop {} has only {avail} frames",
                    self.n_frames, self.window_samples, self.hop
                ));
            }
        }
        let nyquist = self.sample_rate as f64 / 2.0;
        match &self.filterbank {
            Filterbank::Mel {
                n_mels,
                f_min,
                f_max,
                ..
            } => {
                if *n_mels == 0 || *n_mels > 4096 {
                    return v(format!("n_mels={n_mels}: must be in 1..=4096"));
                }
                if !f_min.is_finite() || *f_min < 0.0 {
                    return v(format!("f_min={f_min}: must be finite and >= 0"));
                }
                if !f_max.is_finite() || *f_max > nyquist + 1e-9 {
                    return v(format!(
                        "f_max={f_max}: must not exceed the Nyquist frequency ({nyquist} Hz)"
                    ));
                }
                if f_max <= f_min {
                    return v(format!("f_max={f_max}: must be above f_min ({f_min})"));
                }
            }
            Filterbank::AvidPairs => {
                if !self.n_fft.is_multiple_of(4) {
                    return v(format!(
                        "n_fft={}: AVID pair pooling needs n_fft divisible by 4",
                        self.n_fft
                    ));
                }
            }
        }
        match self.compression {
            Compression::Db {
                amin,
                reference,
                top_db,
            } => {
                if !(amin.is_finite() && amin > 0.0) {
                    return v(format!("amin={amin}: must be finite and > 0"));
                }
                if !(reference.is_finite() && reference > 0.0) {
                    return v(format!("ref={reference}: must be finite and > 0"));
                }
                if let Some(t) = top_db {
                    if !(t.is_finite() && t >= 0.0) {
                        return v(format!("top_db={t}: must be finite and >= 0 (or None)"));
                    }
                }
            }
            Compression::Ln { eps } => {
                if !(eps.is_finite() && eps > 0.0) {
                    return v(format!("log_eps={eps}: must be finite and > 0"));
                }
            }
        }
        if let Some((mean, std)) = &self.norm {
            let f = self.n_bins();
            if mean.len() != f || std.len() != f {
                return v(format!(
                    "normalization has {} means and {} stds, expected {f} each (one per bin)",
                    mean.len(),
                    std.len()
                ));
            }
            if let Some(x) = mean.iter().find(|x| !x.is_finite()) {
                return v(format!("norm_mean holds a non-finite value ({x})"));
            }
            for s in std {
                if !(s.is_finite() && s + self.norm_eps > 0.0) {
                    return v(format!(
                        "norm_std holds {s}: each std + norm_eps must be > 0"
                    ));
                }
            }
        }
        if !(self.norm_eps.is_finite() && self.norm_eps >= 0.0) {
            return v(format!(
                "norm_eps={}: must be finite and >= 0",
                self.norm_eps
            ));
        }
        Ok(())
    }
}

fn hz_to_mel(f: f64, scale: MelScale) -> f64 {
    match scale {
        MelScale::Htk => 2595.0 * (1.0 + f / 700.0).log10(),
        MelScale::Slaney => {
            let f_sp = 200.0 / 3.0;
            let min_log_hz = 1000.0;
            let min_log_mel = min_log_hz / f_sp;
            let logstep = 6.4f64.ln() / 27.0;
            if f >= min_log_hz {
                min_log_mel + (f / min_log_hz).ln() / logstep
            } else {
                f / f_sp
            }
        }
    }
}

fn mel_to_hz(m: f64, scale: MelScale) -> f64 {
    match scale {
        MelScale::Htk => 700.0 * (10f64.powf(m / 2595.0) - 1.0),
        MelScale::Slaney => {
            let f_sp = 200.0 / 3.0;
            let min_log_hz = 1000.0;
            let min_log_mel = min_log_hz / f_sp;
            let logstep = 6.4f64.ln() / 27.0;
            if m >= min_log_mel {
                min_log_hz * (logstep * (m - min_log_mel)).exp()
            } else {
                f_sp * m
            }
        }
    }
}

/// Natural log, accurate to ~1e-13 relative for normal positive inputs and much faster than
/// libm's (the exponent split off, then the atanh series on the mantissa in [0.707, 1.414)).
#[inline]
pub fn fast_ln(x: f64) -> f64 {
    if !(f64::MIN_POSITIVE..f64::INFINITY).contains(&x) {
        return x.ln();
    }
    let bits = x.to_bits();
    let mut e = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let mut m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    if m > std::f64::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let p = 1.0
        + s2 * (1.0 / 3.0
            + s2 * (1.0 / 5.0
                + s2 * (1.0 / 7.0
                    + s2 * (1.0 / 9.0 + s2 * (1.0 / 11.0 + s2 * (1.0 / 13.0 + s2 / 15.0))))));
    e as f64 * std::f64::consts::LN_2 + 2.0 * s * p
}

/// Natural log of a positive, normal, finite f32, branch-free so that loops over it vectorise
/// (exponent split off, atanh series on the mantissa in [0.707, 1.414); error ~1 ulp).
#[inline(always)]
pub fn ln_f32_pos(x: f32) -> f32 {
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let big = m > std::f32::consts::SQRT_2;
    let m = if big { m * 0.5 } else { m };
    let e = e + big as i32;
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let p = 1.0 + s2 * (1.0 / 3.0 + s2 * (1.0 / 5.0 + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0))));
    e as f32 * std::f32::consts::LN_2 + 2.0 * s * p
}

/// A sparse (banded) matrix: each output band is a contiguous run of weighted FFT bins.
#[derive(Debug, Clone)]
pub struct SparseBank {
    /// (first bin, offset into `weights`, number of weights) per band.
    pub bands: Vec<(usize, usize, usize)>,
    pub weights: Vec<f32>,
    /// The same bands with their weights zero-padded to a length class (4 or a multiple of 8),
    /// so that each dot product is a fixed-length vector loop: (first bin, offset into
    /// `padded`) per band.
    starts: Vec<(usize, usize)>,
    padded: Vec<f32>,
    /// Runs of consecutive bands that share a padded length: (length, first band, end band).
    runs: Vec<(usize, usize, usize)>,
    /// Power values `apply` may read: `n_fft / 2 + 1` plus the padding's overhang.
    power_len: usize,
}

/// Padded length class of a band of `len` weights.
fn padded_len(len: usize) -> usize {
    if len <= 4 {
        4
    } else {
        len.div_ceil(8) * 8
    }
}

impl SparseBank {
    /// Builds the bank for a config (the dense weights in f64, stored as f32 like librosa).
    pub fn build(cfg: &SpecConfig) -> SparseBank {
        let n_freqs = cfg.n_fft / 2 + 1;
        let mut bands = Vec::new();
        let mut weights = Vec::new();
        match &cfg.filterbank {
            Filterbank::Mel {
                n_mels,
                f_min,
                f_max,
                scale,
                slaney_norm,
            } => {
                let m_min = hz_to_mel(*f_min, *scale);
                let m_max = hz_to_mel(*f_max, *scale);
                let pts: Vec<f64> = (0..n_mels + 2)
                    .map(|i| {
                        let m = m_min + (m_max - m_min) * i as f64 / (n_mels + 1) as f64;
                        mel_to_hz(m, *scale)
                    })
                    .collect();
                let freqs: Vec<f64> = (0..n_freqs)
                    .map(|k| k as f64 * cfg.sample_rate as f64 / cfg.n_fft as f64)
                    .collect();
                for i in 0..*n_mels {
                    let (lo, c, hi) = (pts[i], pts[i + 1], pts[i + 2]);
                    let enorm = if *slaney_norm { 2.0 / (hi - lo) } else { 1.0 };
                    let row: Vec<f32> = freqs
                        .iter()
                        .map(|&f| {
                            let lower = (f - lo) / (c - lo);
                            let upper = (hi - f) / (hi - c);
                            // librosa stores the weights as float32.
                            (lower.min(upper).max(0.0) * enorm) as f32
                        })
                        .collect();
                    let first = row.iter().position(|&w| w != 0.0);
                    match first {
                        None => bands.push((0, weights.len(), 0)),
                        Some(a) => {
                            let b = row.iter().rposition(|&w| w != 0.0).unwrap_or(a) + 1;
                            bands.push((a, weights.len(), b - a));
                            weights.extend_from_slice(&row[a..b]);
                        }
                    }
                }
            }
            Filterbank::AvidPairs => {
                bands.push((0, 0, 1));
                weights.push(1.0);
                for i in 1..=cfg.n_fft / 4 {
                    bands.push((2 * i - 1, weights.len(), 2));
                    weights.extend_from_slice(&[0.5, 0.5]);
                }
            }
        }
        let mut starts = Vec::with_capacity(bands.len());
        let mut padded = Vec::new();
        let mut runs: Vec<(usize, usize, usize)> = Vec::new();
        let mut power_len = n_freqs;
        for (i, &(start, off, len)) in bands.iter().enumerate() {
            let l = padded_len(len);
            starts.push((start, padded.len()));
            padded.extend_from_slice(&weights[off..off + len]);
            padded.resize(padded.len() + l - len, 0.0);
            power_len = power_len.max(start + l);
            match runs.last_mut() {
                Some(r) if r.0 == l => r.2 = i + 1,
                _ => runs.push((l, i, i + 1)),
            }
        }
        SparseBank {
            bands,
            weights,
            starts,
            padded,
            runs,
            power_len,
        }
    }

    /// Length of the power buffer `apply` reads (values past `n_fft / 2 + 1` must be zeros).
    pub fn power_len(&self) -> usize {
        self.power_len
    }

    /// `out[i] = sum_k w[i][k] * power[k]` over each band's (padded) bins, in a fixed order.
    #[inline(always)]
    pub fn apply(&self, power: &[f32], out: &mut [f32]) {
        assert!(power.len() >= self.power_len && out.len() >= self.starts.len());
        for &(l, a, b) in &self.runs {
            let (starts, out) = (&self.starts[a..b], &mut out[a..b]);
            match l {
                4 => self.run4(power, starts, out),
                8 => self.run8::<1>(power, starts, out),
                16 => self.run8::<2>(power, starts, out),
                24 => self.run8::<3>(power, starts, out),
                32 => self.run8::<4>(power, starts, out),
                _ => {
                    for (o, &(s, off)) in out.iter_mut().zip(starts) {
                        *o = dot8(&power[s..s + l], &self.padded[off..off + l]);
                    }
                }
            }
        }
    }

    #[inline(always)]
    fn run4(&self, power: &[f32], starts: &[(usize, usize)], out: &mut [f32]) {
        for (o, &(s, off)) in out.iter_mut().zip(starts) {
            let p: &[f32; 4] = power[s..s + 4].try_into().unwrap();
            let w: &[f32; 4] = self.padded[off..off + 4].try_into().unwrap();
            *o = (p[0] * w[0] + p[2] * w[2]) + (p[1] * w[1] + p[3] * w[3]);
        }
    }

    #[inline(always)]
    fn run8<const C: usize>(&self, power: &[f32], starts: &[(usize, usize)], out: &mut [f32]) {
        for (o, &(s, off)) in out.iter_mut().zip(starts) {
            *o = dot8(&power[s..s + 8 * C], &self.padded[off..off + 8 * C]);
        }
    }
}

/// Powers `(|X[k]|^2, |X[m - k]|^2)` of the real FFT from `a = Z[k]`, `b = Z[m - k]` of the
/// half-length complex FFT and the twiddle `W^k = wr + i wi`: with the even- and odd-sample
/// spectra `e = (a + conj b) / 2` and `o = (a - conj b) / 2i`, `X[k] = e + W^k o` and
/// `X[m - k] = conj(e - W^k o)` (computed at twice the size, so the powers are scaled by 1/4).
#[inline(always)]
fn split_pair(a: Complex<f64>, b: Complex<f64>, wr: f64, wi: f64) -> (f64, f64) {
    let (e_re, e_im) = (a.re + b.re, a.im - b.im);
    let (o_re, o_im) = (a.im + b.im, b.re - a.re);
    let t_re = wr * o_re - wi * o_im;
    let t_im = wr * o_im + wi * o_re;
    let (u_re, u_im) = (e_re + t_re, e_im + t_im);
    let (v_re, v_im) = (e_re - t_re, e_im - t_im);
    (
        0.25 * (u_re * u_re + u_im * u_im),
        0.25 * (v_re * v_re + v_im * v_im),
    )
}

/// Dot product of two equal slices whose length is a multiple of 8: eight lane sums, then a
/// fixed reduction (vectorises, and stays deterministic).
#[inline(always)]
fn dot8(p: &[f32], w: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    for (pp, ww) in p.chunks_exact(8).zip(w.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += pp[l] * ww[l];
        }
    }
    ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))
}

/// The precomputed parts of a config: window, FFT plan, filterbank. Shared between threads.
///
/// The real FFT of `n_fft` samples is a complex FFT of `n_fft / 2` (even samples as real
/// parts, odd as imaginary), split into the two half-length spectra afterwards; the split is
/// fused with the power computation.
pub struct Engine {
    pub cfg: SpecConfig,
    window: Vec<f64>,
    fft: Arc<dyn Fft<f64>>,
    /// `exp(-2 pi i k / n_fft)` for k = 1..=(n_fft/2 - 1)/2, real and imaginary parts.
    tw_re: Vec<f64>,
    tw_im: Vec<f64>,
    pub bank: SparseBank,
    db_offset: f64,
    norm_mean: Vec<f32>,
    norm_denom: Vec<f32>,
}

/// Per-thread scratch space for one frame.
pub struct Worker {
    z: Vec<Complex<f64>>,
    scratch: Vec<Complex<f64>>,
    power: Vec<f32>,
    bands: Vec<f32>,
    padded: Vec<f32>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine").field("cfg", &self.cfg).finish()
    }
}

impl Engine {
    pub fn new(cfg: SpecConfig) -> Result<Engine> {
        cfg.validate()?;
        let mut window = vec![0.0f64; cfg.n_fft];
        let left = (cfg.n_fft - cfg.win_length) / 2;
        for i in 0..cfg.win_length {
            let phase = 2.0 * std::f64::consts::PI * i as f64 / cfg.win_length as f64;
            window[left + i] = 0.5 - 0.5 * phase.cos();
        }
        let half = cfg.n_fft / 2;
        let fft = FftPlanner::<f64>::new().plan_fft_forward(half);
        let pairs = (half - 1) / 2;
        let (tw_re, tw_im) = (1..=pairs)
            .map(|k| {
                let a = -2.0 * std::f64::consts::PI * k as f64 / cfg.n_fft as f64;
                (a.cos(), a.sin())
            })
            .unzip();
        let bank = SparseBank::build(&cfg);
        let db_offset = match cfg.compression {
            Compression::Db {
                amin, reference, ..
            } => 10.0 * (amin as f64).max(reference as f64).log10(),
            Compression::Ln { .. } => 0.0,
        };
        let (norm_mean, norm_denom) = match &cfg.norm {
            Some((m, s)) => (m.clone(), s.iter().map(|s| s + cfg.norm_eps).collect()),
            None => (Vec::new(), Vec::new()),
        };
        Ok(Engine {
            cfg,
            window,
            fft,
            tw_re,
            tw_im,
            bank,
            db_offset,
            norm_mean,
            norm_denom,
        })
    }

    pub fn n_bins(&self) -> usize {
        self.cfg.n_bins()
    }

    pub fn worker(&self) -> Worker {
        Worker {
            z: vec![Complex::new(0.0, 0.0); self.cfg.n_fft / 2],
            scratch: vec![Complex::new(0.0, 0.0); self.fft.get_inplace_scratch_len()],
            power: vec![0.0; self.bank.power_len()],
            bands: vec![0.0; self.n_bins()],
            padded: Vec::new(),
        }
    }

    /// Features of one frame (n_fft samples), before the window-wide clamp and normalisation.
    pub fn frame(&self, w: &mut Worker, input: &[f32], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F (checked above); same IEEE operations in
                // the same order (no FMA), so results are bit-identical to the other builds.
                return unsafe { self.frame_avx512(w, input, out) };
            }
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked above). The AVX2 build does the same
                // IEEE operations in the same order (no FMA), so results are bit-identical.
                return unsafe { self.frame_avx2(w, input, out) };
            }
        }
        self.frame_impl(w, input, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn frame_avx512(&self, w: &mut Worker, input: &[f32], out: &mut [f32]) {
        self.frame_impl(w, input, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn frame_avx2(&self, w: &mut Worker, input: &[f32], out: &mut [f32]) {
        self.frame_impl(w, input, out)
    }

    #[inline(always)]
    fn frame_impl(&self, w: &mut Worker, input: &[f32], out: &mut [f32]) {
        // Windowed samples, packed in pairs as complex values (even samples the real parts).
        let n = 2 * w.z.len();
        // SAFETY: `Complex<f64>` is `#[repr(C)]` { re, im }, so `z` is `n` contiguous f64
        // values; the view lives only for this loop, while `w.z` is borrowed mutably.
        let flat = unsafe { std::slice::from_raw_parts_mut(w.z.as_mut_ptr() as *mut f64, n) };
        for ((b, x), win) in flat.iter_mut().zip(input).zip(&self.window) {
            *b = *x as f64 * win;
        }
        self.fft.process_with_scratch(&mut w.z, &mut w.scratch);
        // Split into the real FFT's powers (see `split_pair`), clamped so that a zero padding
        // weight in the bank never meets an infinity.
        let m = self.cfg.n_fft / 2;
        let z = &w.z;
        let p = &mut w.power;
        let sq = |v: f64| (v as f32).min(f32::MAX);
        p[0] = sq((z[0].re + z[0].im) * (z[0].re + z[0].im));
        p[m] = sq((z[0].re - z[0].im) * (z[0].re - z[0].im));
        if m.is_multiple_of(2) && m >= 2 {
            let c = z[m / 2];
            p[m / 2] = sq(c.re * c.re + c.im * c.im);
        }
        let h = self.tw_re.len();
        let (p_lo, p_hi) = p[..m].split_at_mut(m - h);
        let p_lo = &mut p_lo[1..=h];
        let z_lo = &z[1..=h];
        let z_hi = &z[m - h..m];
        // Eight pairs at a time in lane arrays (the upper half read backwards), so that the
        // arithmetic vectorises; then the remaining pairs one by one.
        let q = h / 8 * 8;
        for ((((zl, zh), (wr, wi)), pl), ph) in z_lo
            .chunks_exact(8)
            .zip(z_hi.rchunks_exact(8))
            .zip(self.tw_re.chunks_exact(8).zip(self.tw_im.chunks_exact(8)))
            .zip(p_lo.chunks_exact_mut(8))
            .zip(p_hi.rchunks_exact_mut(8))
        {
            let (mut ar, mut ai, mut br, mut bi) = ([0.0f64; 8], [0.0f64; 8], [0.0; 8], [0.0; 8]);
            for l in 0..8 {
                ar[l] = zl[l].re;
                ai[l] = zl[l].im;
                br[l] = zh[7 - l].re;
                bi[l] = zh[7 - l].im;
            }
            let (mut u, mut v) = ([0.0f64; 8], [0.0f64; 8]);
            for l in 0..8 {
                (u[l], v[l]) = split_pair(
                    Complex::new(ar[l], ai[l]),
                    Complex::new(br[l], bi[l]),
                    wr[l],
                    wi[l],
                );
            }
            let (mut uf, mut vf) = ([0.0f32; 8], [0.0f32; 8]);
            for l in 0..8 {
                uf[l] = sq(u[l]);
                vf[l] = sq(v[l]);
            }
            pl.copy_from_slice(&uf);
            for l in 0..8 {
                ph[7 - l] = vf[l];
            }
        }
        for i in q..h {
            let (u, v) = split_pair(z_lo[i], z_hi[h - 1 - i], self.tw_re[i], self.tw_im[i]);
            p_lo[i] = sq(u);
            p_hi[h - 1 - i] = sq(v);
        }
        self.bank.apply(&w.power, &mut w.bands);
        match self.cfg.compression {
            Compression::Db { amin, .. } => {
                for (o, v) in out.iter_mut().zip(&w.bands) {
                    *o = v.max(amin).min(f32::MAX);
                }
                let k = 10.0 / std::f32::consts::LN_10;
                let off = self.db_offset as f32;
                for o in out.iter_mut() {
                    *o = k * ln_f32_pos(*o) - off;
                }
            }
            Compression::Ln { eps } => {
                for (o, v) in out.iter_mut().zip(&w.bands) {
                    *o = (v + eps).min(f32::MAX);
                }
                for o in out.iter_mut() {
                    *o = ln_f32_pos(*o);
                }
            }
        }
    }

    /// The window-wide steps: the top_db clamp over all (T x F) values, then normalisation.
    pub fn finalize(&self, rows: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F (checked above); same operations, same
                // results.
                return unsafe { self.finalize_avx512(rows) };
            }
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked above); same operations, same results.
                return unsafe { self.finalize_avx2(rows) };
            }
        }
        self.finalize_impl(rows)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn finalize_avx512(&self, rows: &mut [f32]) {
        self.finalize_impl(rows)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn finalize_avx2(&self, rows: &mut [f32]) {
        self.finalize_impl(rows)
    }

    #[inline(always)]
    fn finalize_impl(&self, rows: &mut [f32]) {
        if let Compression::Db {
            top_db: Some(top), ..
        } = self.cfg.compression
        {
            // 32 running maxima (max is exact, so the lane split changes nothing; a NaN is
            // skipped, as f32::max does, but with one compare per lane so it vectorises).
            let mut lanes = [f32::NEG_INFINITY; 32];
            let mut chunks = rows.chunks_exact(32);
            for c in &mut chunks {
                for l in 0..32 {
                    lanes[l] = if c[l] > lanes[l] { c[l] } else { lanes[l] };
                }
            }
            let peak = chunks
                .remainder()
                .iter()
                .chain(&lanes)
                .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            let floor = peak - top;
            for v in rows.iter_mut() {
                *v = v.max(floor);
            }
        }
        if !self.norm_mean.is_empty() {
            let f = self.n_bins();
            for row in rows.chunks_exact_mut(f) {
                for ((v, m), d) in row.iter_mut().zip(&self.norm_mean).zip(&self.norm_denom) {
                    *v = (*v - m) / d;
                }
            }
        }
    }

    /// A centred window: `samples` are the window's `window_samples` model-rate samples;
    /// writes the finished (T x F) spectrogram.
    pub fn centred_window(&self, w: &mut Worker, samples: &[f32], out: &mut [f32]) {
        let pad = self.cfg.n_fft / 2;
        let n = samples.len();
        let mut padded = std::mem::take(&mut w.padded);
        padded.clear();
        padded.resize(n + 2 * pad, 0.0);
        padded[pad..pad + n].copy_from_slice(samples);
        if self.cfg.reflect {
            for i in 0..pad {
                padded[pad - 1 - i] = samples[(i + 1).min(n - 1)];
                padded[pad + n + i] = samples[n.saturating_sub(2 + i)];
            }
        }
        let f = self.n_bins();
        for (t, row) in out.chunks_exact_mut(f).enumerate().take(self.cfg.n_frames) {
            let s = t * self.cfg.hop;
            self.frame(w, &padded[s..s + self.cfg.n_fft], row);
        }
        w.padded = padded;
        self.finalize(out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mel_bank_is_sparse_and_peaks_at_one() {
        let bank = SparseBank::build(&SpecConfig::paper16k());
        assert_eq!(bank.bands.len(), 128);
        assert!(bank.weights.len() < 1200, "{} weights", bank.weights.len());
        let peak = bank.weights.iter().fold(0.0f32, |m, &w| m.max(w));
        assert!(peak <= 1.0 && peak > 0.9);
        // The padded, length-classed apply equals the plain sparse sum.
        let mut power: Vec<f32> = (0..513).map(|i| ((i * 37) % 101) as f32 + 0.5).collect();
        power.resize(bank.power_len(), 0.0);
        let mut out = vec![0.0f32; 128];
        bank.apply(&power, &mut out);
        for (i, &(start, off, len)) in bank.bands.iter().enumerate() {
            let want: f64 = (0..len)
                .map(|j| power[start + j] as f64 * bank.weights[off + j] as f64)
                .sum();
            assert!((out[i] as f64 - want).abs() <= 1e-5 * want, "band {i}");
        }
    }

    #[test]
    fn fast_ln_matches_libm() {
        let mut x = 1e-300f64;
        while x < 1e300 {
            for y in [x, x * 1.37, x * 1.4143, x * 1.99] {
                let (a, b) = (fast_ln(y), y.ln());
                assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{y}: {a} vs {b}");
            }
            x *= 7.3;
        }
        assert_eq!(fast_ln(1.0), 0.0);
        let mut x = 1e-37f32;
        while x < 1e38 {
            for y in [x, x * 1.37, x * 1.4143, x * 1.99] {
                let (a, b) = (ln_f32_pos(y) as f64, (y as f64).ln());
                assert!((a - b).abs() <= 3e-7 * b.abs().max(1.0), "{y}: {a} vs {b}");
            }
            x *= 3.1;
        }
        assert!(fast_ln(0.0) == f64::NEG_INFINITY);
    }

    #[test]
    fn slaney_scale_round_trips() {
        for f in [0.0, 300.0, 999.0, 1000.0, 4321.0, 8000.0] {
            for s in [MelScale::Htk, MelScale::Slaney] {
                assert!((mel_to_hz(hz_to_mel(f, s), s) - f).abs() < 1e-6);
            }
        }
        assert!((hz_to_mel(1000.0, MelScale::Slaney) - 15.0).abs() < 1e-12);
    }

    #[test]
    fn sine_lands_in_the_right_band_and_silence_is_floor() {
        let e = Engine::new(SpecConfig::paper16k()).unwrap();
        let mut w = e.worker();
        let x: Vec<f32> = (0..1024)
            .map(|i| (2.0 * std::f32::consts::PI * 1000.0 * i as f32 / 16000.0).sin())
            .collect();
        let mut out = vec![0.0; 128];
        e.frame(&mut w, &x, &mut out);
        let best = (0..128).max_by(|&a, &b| out[a].total_cmp(&out[b])).unwrap();
        let centre = 700.0 * (10f64.powf((best + 1) as f64 * 2840.03 / 129.0 / 2595.0) - 1.0);
        assert!(
            (centre - 1000.0).abs() < 100.0,
            "band {best} centre {centre}"
        );
        e.frame(&mut w, &[0.0; 1024], &mut out);
        assert!(out.iter().all(|&v| (v + 100.0).abs() < 1e-4));
    }

    #[test]
    fn split_real_fft_power_matches_a_direct_dft() {
        for n_fft in [2usize, 6, 8, 30, 64, 1024] {
            let mut c = SpecConfig::paper16k();
            c.n_fft = n_fft;
            c.win_length = n_fft;
            c.filterbank = Filterbank::Mel {
                n_mels: 4,
                f_min: 0.0,
                f_max: 8000.0,
                scale: MelScale::Htk,
                slaney_norm: false,
            };
            let e = Engine::new(c).unwrap();
            let mut w = e.worker();
            let x: Vec<f32> = (0..n_fft)
                .map(|i| ((i * 7919 + 13) % 1000) as f32 / 500.0 - 1.0)
                .collect();
            let mut out = vec![0.0; 4];
            e.frame(&mut w, &x, &mut out);
            for k in 0..=n_fft / 2 {
                let (mut re, mut im) = (0.0f64, 0.0f64);
                for (i, &v) in x.iter().enumerate() {
                    let a = -2.0 * std::f64::consts::PI * (k * i) as f64 / n_fft as f64;
                    re += v as f64 * e.window[i] * a.cos();
                    im += v as f64 * e.window[i] * a.sin();
                }
                let want = re * re + im * im;
                let got = w.power[k] as f64;
                assert!(
                    (got - want).abs() <= 1e-6 * want + 1e-9,
                    "n_fft={n_fft} bin {k}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn top_db_clamps_over_the_whole_window() {
        let e = Engine::new(SpecConfig::paper16k()).unwrap();
        let mut rows = vec![-150.0f32; 256];
        rows[3] = 10.0;
        e.finalize(&mut rows);
        assert_eq!(rows[3], 10.0);
        assert_eq!(rows[200], -90.0);
    }

    #[test]
    fn bad_configs_are_rejected_with_names() {
        let mut c = SpecConfig::paper16k();
        c.hop = 0;
        assert!(c.validate().unwrap_err().message.contains("hop_length=0"));
        let mut c = SpecConfig::paper16k();
        c.win_length = 2048;
        assert!(c
            .validate()
            .unwrap_err()
            .message
            .contains("win_length=2048"));
        let mut c = SpecConfig::paper16k();
        c.filterbank = Filterbank::Mel {
            n_mels: 64,
            f_min: 0.0,
            f_max: 9000.0,
            scale: MelScale::Htk,
            slaney_norm: false,
        };
        assert!(c.validate().unwrap_err().message.contains("f_max=9000"));
        let mut c = SpecConfig::paper16k();
        c.norm = Some((vec![0.0; 3], vec![1.0; 3]));
        assert!(c.validate().is_err());
    }

    #[test]
    fn avid_pairs_pool_power() {
        let mut c = SpecConfig::paper16k();
        c.filterbank = Filterbank::AvidPairs;
        let bank = SparseBank::build(&c);
        assert_eq!(bank.bands.len(), 257);
        let mut power: Vec<f32> = (0..513).map(|i| i as f32).collect();
        power.resize(bank.power_len(), 0.0);
        let mut out = vec![0.0f32; 257];
        bank.apply(&power, &mut out);
        assert_eq!(out[0], 0.0);
        assert_eq!(out[1], 1.5);
        assert_eq!(out[256], 511.5);
    }
}
