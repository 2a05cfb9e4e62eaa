//! Rational polyphase resampler with a Hann-windowed sinc, the filter of
//! `torchaudio.functional.resample` (`sinc_interp_hann`), carrying its state across blocks.
//!
//! Output sample `k * new + p` is `sum_j x[k * orig + j - width] * h[p][j]` with `x[i] = 0` before
//! the start, exactly torchaudio's zero-padded strided convolution. Streaming emits a group of
//! `new` outputs as soon as the inputs it reads have all arrived, so the streamed outputs are a
//! prefix of the one-shot outputs, bit for bit.

use crate::error::{DspError, Result};

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        let t = a % b;
        a = b;
        b = t;
    }
    a
}

/// The polyphase filter for one rate pair.
#[derive(Debug, Clone)]
pub struct ResampleKernel {
    /// Reduced input step per output group.
    pub orig: usize,
    /// Reduced outputs per group.
    pub new: usize,
    /// Left zero padding, in input samples.
    pub width: usize,
    /// Taps per phase (2 * width + orig).
    pub taps: usize,
    coeffs: Vec<f32>,
    /// Per phase, the taps as (polyphase component, offset, coefficient), component-major.
    plan: Vec<(usize, usize, f32)>,
}

/// Largest filter we accept (phases x taps), so that an odd rate pair cannot exhaust memory.
const MAX_COEFFS: usize = 4_000_000;

impl ResampleKernel {
    /// Builds the filter for `from_hz -> to_hz` with torchaudio's parameters.
    pub fn new(from_hz: u32, to_hz: u32, lowpass_filter_width: u32, rolloff: f64) -> Result<Self> {
        if from_hz == 0 {
            return Err(DspError::value("rate=0: the capture rate must be positive"));
        }
        if to_hz == 0 {
            return Err(DspError::value("model_rate_hz=0: must be positive"));
        }
        if lowpass_filter_width == 0 {
            return Err(DspError::value("lowpass_filter_width=0: must be positive"));
        }
        if !(rolloff > 0.0 && rolloff <= 1.0) {
            return Err(DspError::value(format!(
                "rolloff={rolloff}: must be in (0, 1]"
            )));
        }
        let g = gcd(from_hz as u64, to_hz as u64);
        let orig = (from_hz as u64 / g) as usize;
        let new = (to_hz as u64 / g) as usize;
        if orig == new {
            return Ok(ResampleKernel {
                orig: 1,
                new: 1,
                width: 0,
                taps: 1,
                coeffs: vec![1.0],
                plan: vec![(0, 0, 1.0)],
            });
        }
        let lpw = lowpass_filter_width as f64;
        let base = orig.min(new) as f64 * rolloff;
        let width = (lpw * orig as f64 / base).ceil() as usize;
        let taps = 2 * width + orig;
        if taps.saturating_mul(new) > MAX_COEFFS {
            return Err(DspError::value(format!(
                "rate={from_hz} -> model_rate_hz={to_hz}: the reduced ratio {orig}:{new} needs a \
                 filter of {} coefficients, too large; capture at a rate with a simpler ratio",
                taps.saturating_mul(new)
            )));
        }
        let scale = base / orig as f64;
        let mut coeffs = Vec::with_capacity(new * taps);
        for p in 0..new {
            for j in 0..taps {
                let idx = (j as f64 - width as f64) / orig as f64;
                let mut t = (-(p as f64) / new as f64 + idx) * base;
                t = t.clamp(-lpw, lpw);
                let w = (t * std::f64::consts::PI / lpw / 2.0).cos().powi(2);
                let tp = t * std::f64::consts::PI;
                let s = if tp == 0.0 { 1.0 } else { tp.sin() / tp };
                coeffs.push((s * w * scale) as f32);
            }
        }
        let mut plan = Vec::with_capacity(coeffs.len());
        for p in 0..new {
            for r in 0..orig {
                for j in (r..taps).step_by(orig) {
                    plan.push((r, j / orig, coeffs[p * taps + j]));
                }
            }
        }
        Ok(ResampleKernel {
            orig,
            new,
            width,
            taps,
            coeffs,
            plan,
        })
    }

    /// The filter, phase-major: `new` rows of `taps` coefficients.
    pub fn coefficients(&self) -> &[f32] {
        &self.coeffs
    }

    /// True when input and output rates are equal (samples pass through unchanged).
    pub fn is_identity(&self) -> bool {
        self.orig == 1 && self.new == 1 && self.width == 0
    }

    /// Number of complete output groups once `n` input samples have arrived.
    pub fn groups_complete(&self, n: i64) -> i64 {
        if self.is_identity() {
            return n.max(0);
        }
        // Group k reads inputs up to k*orig + width + orig - 1.
        let avail = n - self.width as i64;
        if avail <= 0 {
            0
        } else {
            avail / self.orig as i64
        }
    }

    /// Model-rate samples available once `n` capture samples have arrived.
    pub fn outputs_complete(&self, n: i64) -> i64 {
        self.groups_complete(n) * self.new as i64
    }

    /// Computes groups `k0..k1` into `out` (len (k1-k0)*new). `x` holds inputs starting at
    /// absolute index `x_start`; it must cover every input the groups read.
    ///
    /// Each output is accumulated from 0 over the taps in ascending order, whatever the chunking,
    /// so batch and streaming results are bit-identical; the loop runs across outputs (on the
    /// input split into its `orig` polyphase components), which vectorises.
    pub fn compute_groups(&self, x: &[f32], x_start: i64, k0: i64, k1: i64, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F (checked above); same IEEE operations in
                // the same order (no FMA), so results are bit-identical to the other builds.
                return unsafe { self.compute_groups_avx512(x, x_start, k0, k1, out) };
            }
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked above). The AVX2 build does the same
                // IEEE operations in the same order (no FMA), so results are bit-identical.
                return unsafe { self.compute_groups_avx2(x, x_start, k0, k1, out) };
            }
        }
        self.compute_groups_impl(x, x_start, k0, k1, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn compute_groups_avx512(
        &self,
        x: &[f32],
        x_start: i64,
        k0: i64,
        k1: i64,
        out: &mut [f32],
    ) {
        self.compute_groups_impl(x, x_start, k0, k1, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn compute_groups_avx2(
        &self,
        x: &[f32],
        x_start: i64,
        k0: i64,
        k1: i64,
        out: &mut [f32],
    ) {
        self.compute_groups_impl(x, x_start, k0, k1, out)
    }

    #[inline(always)]
    fn compute_groups_impl(&self, x: &[f32], x_start: i64, k0: i64, k1: i64, out: &mut [f32]) {
        if self.is_identity() {
            let off = (k0 - x_start) as usize;
            out.copy_from_slice(&x[off..off + (k1 - k0) as usize]);
            return;
        }
        const CHUNK: i64 = 2048;
        let (orig, new, taps) = (self.orig, self.new, self.taps);
        let q_max = (taps - 1) / orig;
        // Polyphase components side by side in one buffer (stride `clen`), and each phase's
        // taps as (offset into that buffer, coefficient).
        let mut comps: Vec<f32> = Vec::new();
        let mut offs: Vec<(usize, f32)> = Vec::with_capacity(taps);
        let mut acc: Vec<f32> = Vec::new();
        let mut k = k0;
        while k < k1 {
            let ng = (k1 - k).min(CHUNK) as usize;
            let base = (k * orig as i64 - self.width as i64 - x_start) as usize;
            let clen = ng + q_max + 1;
            // Split the input into its polyphase components (zeros past the end of `x`, which
            // only the unused tail of the last block reads).
            let full = (x.len().saturating_sub(base) / orig).min(clen);
            comps.clear();
            comps.resize(orig * clen, 0.0);
            let src = &x[base..base + full * orig];
            match orig {
                2 => split_phases::<2>(src, &mut comps, clen),
                3 => split_phases::<3>(src, &mut comps, clen),
                4 => split_phases::<4>(src, &mut comps, clen),
                _ => {
                    for (r, dst) in comps.chunks_exact_mut(clen).enumerate() {
                        for (d, c) in dst.iter_mut().zip(src.chunks_exact(orig)) {
                            *d = c[r];
                        }
                    }
                }
            }
            for (r, dst) in comps.chunks_exact_mut(clen).enumerate() {
                for (i, d) in dst.iter_mut().enumerate().skip(full) {
                    *d = x.get(base + i * orig + r).copied().unwrap_or(0.0);
                }
            }
            let off = (k - k0) as usize * new;
            let dst = &mut out[off..off + ng * new];
            for p in 0..new {
                acc.clear();
                acc.resize(ng, 0.0);
                // Taps in (component, offset) order: a fixed order, the same for every
                // chunking. Blocks of 16 outputs stay in registers across all taps.
                offs.clear();
                offs.extend(
                    self.plan[p * taps..(p + 1) * taps]
                        .iter()
                        .map(|&(r, q, h)| (r * clen + q, h)),
                );
                // 128 or 64 outputs (8 vector registers of independent sums) hide the add
                // latency; then 16, then one at a time. Every output sees the same operations in the same order.
                let mut i0 = 0;
                while i0 + 128 <= ng {
                    i0 = block_sums::<128>(&comps, &offs, i0, &mut acc);
                }
                while i0 + 64 <= ng {
                    i0 = block_sums::<64>(&comps, &offs, i0, &mut acc);
                }
                while i0 + 16 <= ng {
                    i0 = block_sums::<16>(&comps, &offs, i0, &mut acc);
                }
                for (i, slot) in acc.iter_mut().enumerate().skip(i0) {
                    let mut a = 0.0f32;
                    for &(o, hj) in &offs {
                        a += hj * comps[o + i];
                    }
                    *slot = a;
                }
                if new == 1 {
                    dst.copy_from_slice(&acc);
                } else {
                    for (i, &a) in acc.iter().enumerate() {
                        dst[i * new + p] = a;
                    }
                }
            }
            k += ng as i64;
        }
    }
}

/// `acc[i0..i0 + B] = sum over taps (o, h) of h * comps[o + i..]`, taps in order; returns
/// `i0 + B`.
#[inline(always)]
fn block_sums<const B: usize>(
    comps: &[f32],
    offs: &[(usize, f32)],
    i0: usize,
    acc: &mut [f32],
) -> usize {
    let mut a = [0.0f32; B];
    for &(o, hj) in offs {
        let c: &[f32; B] = comps[o + i0..o + i0 + B].try_into().unwrap();
        for l in 0..B {
            a[l] += hj * c[l];
        }
    }
    acc[i0..i0 + B].copy_from_slice(&a);
    i0 + B
}

/// Writes component `r` of `src` (every `O`-th sample from `r`) to `dst[r * clen..]`.
#[inline(always)]
fn split_phases<const O: usize>(src: &[f32], dst: &mut [f32], clen: usize) {
    for (r, part) in dst.chunks_exact_mut(clen).enumerate().take(O) {
        for (d, c) in part.iter_mut().zip(src.chunks_exact(O)) {
            *d = c[r];
        }
    }
}

/// Streaming state: the input history the next group needs.
#[derive(Debug, Clone)]
pub struct Resampler {
    hist: Vec<f32>,
    hist_start: i64,
    next_group: i64,
    n_in: i64,
}

impl Resampler {
    pub fn new(kernel: &ResampleKernel) -> Self {
        Resampler {
            hist: vec![0.0; kernel.width],
            hist_start: -(kernel.width as i64),
            next_group: 0,
            n_in: 0,
        }
    }

    /// Input samples consumed so far.
    pub fn consumed(&self) -> i64 {
        self.n_in
    }

    /// Appends input and pushes every newly complete output to `out`.
    pub fn push(&mut self, kernel: &ResampleKernel, x: &[f32], out: &mut Vec<f32>) {
        self.n_in += x.len() as i64;
        if kernel.is_identity() {
            out.extend_from_slice(x);
            self.next_group = self.n_in;
            return;
        }
        self.hist.extend_from_slice(x);
        let k1 = kernel.groups_complete(self.n_in);
        if k1 > self.next_group {
            let start = out.len();
            out.resize(start + ((k1 - self.next_group) as usize) * kernel.new, 0.0);
            kernel.compute_groups(
                &self.hist,
                self.hist_start,
                self.next_group,
                k1,
                &mut out[start..],
            );
            self.next_group = k1;
        }
        let keep_from = self.next_group * kernel.orig as i64 - kernel.width as i64;
        let drop = (keep_from - self.hist_start).max(0) as usize;
        if drop > 0 {
            self.hist.drain(..drop.min(self.hist.len()));
            self.hist_start += drop as i64;
        }
    }

    /// Ends the signal: pads zeros on the right like torchaudio and pushes the outputs still
    /// missing, so that everything pushed in total equals `resample_full` of the whole input.
    /// The resampler is reset afterwards.
    pub fn finish(&mut self, kernel: &ResampleKernel, out: &mut Vec<f32>) {
        let n = self.n_in;
        let target = (n as usize * kernel.new).div_ceil(kernel.orig) as i64;
        let done = self.next_group * kernel.new as i64;
        if !kernel.is_identity() && target > done {
            let start = out.len();
            self.push(kernel, &vec![0.0; kernel.width + kernel.orig], out);
            out.truncate(start + (target - done) as usize);
        }
        *self = Resampler::new(kernel);
    }

    /// Jumps `n` input samples ahead as if they were zeros whose outputs are not needed: the
    /// history becomes zeros. Used for long gaps, where the outputs are replaced by later zeros.
    pub fn skip_zeros(&mut self, kernel: &ResampleKernel, n: i64) {
        self.n_in += n;
        if kernel.is_identity() {
            self.next_group = self.n_in;
            return;
        }
        self.next_group = kernel.groups_complete(self.n_in);
        self.hist_start = self.next_group * kernel.orig as i64 - kernel.width as i64;
        self.hist.clear();
        self.hist
            .resize((self.n_in - self.hist_start).max(0) as usize, 0.0);
    }
}

/// One-shot resampling of a whole signal, zero-padded at both ends like torchaudio; the output
/// has `ceil(len * new / orig)` samples.
pub fn resample_full(kernel: &ResampleKernel, x: &[f32]) -> Vec<f32> {
    if kernel.is_identity() {
        return x.to_vec();
    }
    let n = x.len();
    let target = (n * kernel.new).div_ceil(kernel.orig);
    let groups = target.div_ceil(kernel.new) as i64;
    let mut padded = vec![0.0f32; kernel.width];
    padded.extend_from_slice(x);
    padded.resize(padded.len() + kernel.width + kernel.orig + kernel.taps, 0.0);
    let mut out = vec![0.0f32; groups as usize * kernel.new];
    kernel.compute_groups(&padded, -(kernel.width as i64), 0, groups, &mut out);
    out.truncate(target);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signal(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as f32 * 0.37).sin() + 0.3 * (i as f32 * 0.011).cos()) * 0.5)
            .collect()
    }

    #[test]
    fn kernel_shape_matches_torchaudio() {
        let k = ResampleKernel::new(32000, 16000, 6, 0.99).unwrap();
        assert_eq!((k.orig, k.new, k.width, k.taps), (2, 1, 13, 28));
        let dc: f32 = k.coeffs.iter().sum();
        assert!((dc - 1.00046).abs() < 1e-4, "dc gain {dc}");
        let k = ResampleKernel::new(32000, 24000, 6, 0.99).unwrap();
        assert_eq!((k.orig, k.new, k.width), (4, 3, 9));
        let k = ResampleKernel::new(48000, 16000, 6, 0.99).unwrap();
        assert_eq!((k.orig, k.new, k.width), (3, 1, 19));
        assert!(ResampleKernel::new(16000, 16000, 6, 0.99)
            .unwrap()
            .is_identity());
        assert!(ResampleKernel::new(0, 16000, 6, 0.99).is_err());
        assert!(ResampleKernel::new(44101, 16001, 6, 0.99).is_err());
    }

    #[test]
    fn streaming_is_a_prefix_of_one_shot() {
        for (a, b) in [
            (32000, 16000),
            (32000, 24000),
            (48000, 16000),
            (16000, 16000),
        ] {
            let k = ResampleKernel::new(a, b, 6, 0.99).unwrap();
            let x = signal(5003);
            let full = resample_full(&k, &x);
            assert_eq!(full.len(), (5003 * k.new).div_ceil(k.orig));
            let mut r = Resampler::new(&k);
            let mut out = Vec::new();
            let mut pos = 0;
            for (i, step) in [1usize, 7, 333, 1067, 2, 1500].iter().cycle().enumerate() {
                if pos >= x.len() || i > 100 {
                    break;
                }
                let end = (pos + step).min(x.len());
                r.push(&k, &x[pos..end], &mut out);
                pos = end;
            }
            assert_eq!(out.len() as i64, k.outputs_complete(5003));
            assert_eq!(&full[..out.len()], &out[..]);
            r.finish(&k, &mut out);
            assert_eq!(full, out);
        }
    }

    #[test]
    fn dc_passes_and_sine_keeps_amplitude() {
        let k = ResampleKernel::new(32000, 16000, 6, 0.99).unwrap();
        let x: Vec<f32> = (0..8000)
            .map(|i| (2.0 * std::f32::consts::PI * 1000.0 * i as f32 / 32000.0).sin())
            .collect();
        let y = resample_full(&k, &x);
        let peak = y[500..3500].iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!((peak - 1.0).abs() < 2e-3, "peak {peak}");
    }

    #[test]
    fn skip_zeros_matches_pushing_zeros_afterwards() {
        let k = ResampleKernel::new(32000, 24000, 6, 0.99).unwrap();
        let x = signal(1000);
        let mut a = Resampler::new(&k);
        let mut b = Resampler::new(&k);
        let (mut oa, mut ob) = (Vec::new(), Vec::new());
        a.push(&k, &x, &mut oa);
        b.push(&k, &x, &mut ob);
        a.push(&k, &vec![0.0; 5000], &mut oa);
        b.skip_zeros(&k, 4000);
        ob.resize(k.outputs_complete(b.consumed()) as usize, 0.0);
        b.push(&k, &[0.0; 1000], &mut ob);
        a.push(&k, &x, &mut oa);
        b.push(&k, &x, &mut ob);
        assert_eq!(oa.len(), ob.len());
        let n = oa.len();
        assert_eq!(&oa[n - 800..], &ob[n - 800..]);
    }
}
