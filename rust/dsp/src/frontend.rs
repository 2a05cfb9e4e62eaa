//! Batch windows of one recording and the streaming state, built from the same routines.

use std::collections::VecDeque;
use std::sync::Arc;

use crate::clock::CaptureClock;
use crate::decode::{downmix, validate_mask, Decoding, Samples};
use crate::error::{DspError, Result};
use crate::resample::{ResampleKernel, Resampler};
use crate::spectrum::{Engine, Worker};

fn floor_div(a: i64, b: i64) -> i64 {
    a.div_euclid(b)
}

/// Runs `f(state, first_row, rows)` over contiguous row ranges of `out`, on up to `threads`
/// scoped threads (inline when one thread or little work).
fn par_rows<S, I, F>(out: &mut [f32], row_len: usize, threads: usize, init: I, f: F)
where
    I: Fn() -> S + Sync,
    F: Fn(&mut S, usize, &mut [f32]) + Sync,
{
    if row_len == 0 || out.is_empty() {
        return;
    }
    let rows = out.len() / row_len;
    let threads = threads.clamp(1, rows.max(1));
    if threads == 1 {
        let mut s = init();
        f(&mut s, 0, out);
        return;
    }
    let per = rows.div_ceil(threads);
    std::thread::scope(|scope| {
        for (i, chunk) in out.chunks_mut(per * row_len).enumerate() {
            let (init, f) = (&init, &f);
            scope.spawn(move || {
                let mut s = init();
                f(&mut s, i * per, chunk);
            });
        }
    });
}

/// Model-rate span `[a, b)` of the window that ends at model sample `m`.
fn window_span(engine: &Engine, m: i64) -> (i64, i64) {
    let c = &engine.cfg;
    if c.center {
        (m - c.window_samples as i64, m)
    } else {
        let last = floor_div(m - c.n_fft as i64, c.hop as i64);
        let first = last - c.n_frames as i64 + 1;
        (first * c.hop as i64, last * c.hop as i64 + c.n_fft as i64)
    }
}

/// Reusable per-thread buffers for `batch`, so repeated calls do not fault in fresh pages.
#[derive(Default)]
struct BatchScratch {
    mono: Vec<f32>,
    model: Vec<f32>,
    frames: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<BatchScratch> = std::cell::RefCell::new(BatchScratch::default());
}

/// Frames (capture samples) of `samples[a..b]` as a sub-block.
fn sub_block(samples: Samples<'_>, channels: usize, a: usize, b: usize) -> Samples<'_> {
    let (a, b) = (a * channels, b * channels);
    match samples {
        Samples::I16(d) => Samples::I16(&d[a..b]),
        Samples::U16(d) => Samples::U16(&d[a..b]),
        Samples::I32(d) => Samples::I32(&d[a..b]),
        Samples::F32(d) => Samples::F32(&d[a..b]),
    }
}

/// Spectrograms of the windows ending at capture-rate sample indices `ends` (exclusive) of one
/// recording, written to `out` as N x (T x F). Element i equals what a `Stream` gives after
/// being pushed `samples[..ends[i]]`. Only the capture and model samples the windows need are
/// decoded and resampled; a frame shared by several windows is computed once.
#[allow(clippy::too_many_arguments)]
pub fn batch(
    engine: &Engine,
    kernel: &ResampleKernel,
    samples: Samples<'_>,
    channels: usize,
    mask: Option<&[bool]>,
    decoding: Decoding,
    ends: &[i64],
    threads: usize,
    out: &mut [f32],
) -> Result<()> {
    let used = validate_mask(channels, mask)?;
    if samples.is_empty() {
        return Err(DspError::value(
            "samples is empty: it must hold at least one frame",
        ));
    }
    if !samples.len().is_multiple_of(channels) {
        return Err(DspError::value(format!(
            "samples holds {} values, not a whole number of {channels}-channel frames",
            samples.len()
        )));
    }
    if let Samples::F32(d) = samples {
        if let Some(pos) = d.iter().position(|v| !v.is_finite()) {
            return Err(DspError::value(format!(
                "samples holds a non-finite sample ({}) at frame {}, channel {}",
                d[pos],
                pos / channels,
                pos % channels
            )));
        }
    }
    let n = (samples.len() / channels) as i64;
    for (i, &e) in ends.iter().enumerate() {
        if e < 0 || e > n {
            return Err(DspError::value(format!(
                "end_samples[{i}]={e}: must be in 0..={n} (the recording's length)"
            )));
        }
    }
    let cfg = &engine.cfg;
    let (t, f) = (cfg.n_frames, engine.n_bins());
    if out.len() != ends.len() * t * f {
        return Err(DspError::value("output buffer has the wrong size"));
    }
    if ends.is_empty() {
        return Ok(());
    }
    let models: Vec<i64> = ends.iter().map(|&e| kernel.outputs_complete(e)).collect();
    let m_hi = *models.iter().max().unwrap_or(&0);
    let m_lo = models
        .iter()
        .map(|&m| window_span(engine, m).0)
        .min()
        .unwrap_or(0);
    let max_end = *ends.iter().max().unwrap_or(&0);
    // Groups (and so capture samples) the windows read.
    let new = kernel.new as i64;
    let k_lo = floor_div(m_lo.max(0), new);
    let k_hi = kernel.groups_complete(max_end);
    let base = if m_lo < 0 { m_lo } else { k_lo * new };
    let c_lo = k_lo * kernel.orig as i64 - kernel.width as i64;
    SCRATCH.with(|cell| -> Result<()> {
        let mut guard = cell.borrow_mut();
        let sc = &mut *guard;
        // Decoded capture samples from c_lo (zeros before the start).
        sc.mono.clear();
        sc.mono.resize((-c_lo).max(0) as usize, 0.0);
        let a = c_lo.max(0) as usize;
        if (max_end as usize) > a {
            let block = sub_block(samples, channels, a, max_end as usize);
            downmix(block, channels, &used, decoding, &mut sc.mono)?;
        }
        // Model samples from `base` (zeros before the start).
        sc.model.clear();
        sc.model.resize((m_hi - base).max(0) as usize, 0.0);
        if k_hi > k_lo {
            let off = (k_lo * new - base) as usize;
            let body = &mut sc.model[off..off + ((k_hi - k_lo) * new) as usize];
            let mono = &sc.mono;
            let per = 256usize;
            par_rows(
                body,
                kernel.new * per,
                threads,
                || (),
                |_, first, rows| {
                    let k0 = k_lo + (first * per) as i64;
                    let k1 = k0 + (rows.len() / kernel.new) as i64;
                    kernel.compute_groups(mono, c_lo, k0, k1, rows);
                },
            );
        }
        let model = &sc.model;
        let row = t * f;
        if cfg.center {
            let w = cfg.window_samples as i64;
            par_rows(
                out,
                row,
                threads,
                || engine.worker(),
                |wk, first, rows| {
                    for (j, dst) in rows.chunks_exact_mut(row).enumerate() {
                        let a = (models[first + j] - w - base) as usize;
                        engine.centred_window(wk, &model[a..a + w as usize], dst);
                    }
                },
            );
            return Ok(());
        }
        // Frames on the absolute grid: compute each needed frame once, then assemble windows.
        let (hop, n_fft) = (cfg.hop as i64, cfg.n_fft as i64);
        let lasts: Vec<i64> = models.iter().map(|&m| floor_div(m - n_fft, hop)).collect();
        let lo = lasts.iter().min().copied().unwrap_or(0) - t as i64 + 1;
        let hi = lasts.iter().max().copied().unwrap_or(0);
        let n_frames = (hi - lo + 1) as usize;
        if ends.len() == 1 {
            // One window: its frames are exactly the output rows.
            par_rows(
                out,
                f,
                threads,
                || engine.worker(),
                |wk, first, rows| {
                    for (j, dst) in rows.chunks_exact_mut(f).enumerate() {
                        let a = ((lo + (first + j) as i64) * hop - base) as usize;
                        engine.frame(wk, &model[a..a + cfg.n_fft], dst);
                    }
                },
            );
            engine.finalize(out);
            return Ok(());
        }
        let mut needed = vec![false; n_frames];
        for &l in &lasts {
            let a = (l - t as i64 + 1 - lo) as usize;
            needed[a..a + t].iter_mut().for_each(|x| *x = true);
        }
        sc.frames.clear();
        sc.frames.resize(n_frames * f, 0.0);
        par_rows(
            &mut sc.frames,
            f,
            threads,
            || engine.worker(),
            |wk, first, rows| {
                for (j, dst) in rows.chunks_exact_mut(f).enumerate() {
                    let idx = first + j;
                    if needed[idx] {
                        let a = ((lo + idx as i64) * hop - base) as usize;
                        engine.frame(wk, &model[a..a + cfg.n_fft], dst);
                    }
                }
            },
        );
        let frames = &sc.frames;
        par_rows(
            out,
            row,
            threads,
            || (),
            |_, first, rows| {
                for (j, dst) in rows.chunks_exact_mut(row).enumerate() {
                    let a = (lasts[first + j] - t as i64 + 1 - lo) as usize;
                    dst.copy_from_slice(&frames[a * f..(a + t) * f]);
                    engine.finalize(dst);
                }
            },
        );
        Ok(())
    })?;
    SCRATCH.with(|cell| {
        // Keep the buffers for the next call, but not the memory of a huge recording.
        let mut guard = cell.borrow_mut();
        let sc = &mut *guard;
        for v in [&mut sc.mono, &mut sc.model, &mut sc.frames] {
            if v.capacity() > 1 << 22 {
                *v = Vec::new();
            }
        }
    });
    Ok(())
}

/// What `Stream::window` reports besides the spectrogram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowInfo {
    /// Capture-rate index (exclusive) of the end of everything pushed, in the caller's numbering.
    pub end_sample: i64,
    /// Share of the window's capture span that is real signal (not gap fill nor before start).
    pub real_fraction: f64,
    /// Capture samples of gap fill inside the window's span.
    pub gap_samples: i64,
}

/// Streaming state for one capture stream.
pub struct Stream {
    engine: Arc<Engine>,
    kernel: Arc<ResampleKernel>,
    channels: usize,
    used: Vec<usize>,
    decoding: Decoding,
    capture_rate: u32,
    rs: Resampler,
    model: Vec<f32>,
    model_start: i64,
    keep: usize,
    rows: Vec<f32>,
    next_frame: i64,
    zero_row: Vec<f32>,
    worker: Worker,
    origin: Option<i64>,
    gaps: VecDeque<(i64, i64)>,
    clock: CaptureClock,
    mono: Vec<f32>,
    produced: Vec<f32>,
    gap_limit: i64,
    pruned_gap: i64,
}

impl Stream {
    pub fn new(
        engine: Arc<Engine>,
        kernel: Arc<ResampleKernel>,
        channels: usize,
        capture_rate: u32,
        mask: Option<&[bool]>,
        decoding: Decoding,
        history: usize,
    ) -> Result<Stream> {
        let used = validate_mask(channels, mask)?;
        if capture_rate == 0 {
            return Err(DspError::value("rate=0: the capture rate must be positive"));
        }
        let cfg = &engine.cfg;
        // `history` extra model samples are retained so that `window_at` can serve windows
        // ending that much before the newest sample.
        let keep = cfg.span() + 2 * cfg.hop + cfg.n_fft + history;
        let f = engine.n_bins();
        let mut worker = engine.worker();
        let mut zero_row = vec![0.0f32; f];
        engine.frame(&mut worker, &vec![0.0; cfg.n_fft], &mut zero_row);
        let t = cfg.n_frames;
        let rows = zero_row.repeat(t);
        let next_frame = floor_div(-(cfg.n_fft as i64), cfg.hop as i64) + 1;
        let gap_limit = ((keep + cfg.n_fft + 2 * cfg.hop) * kernel.orig).div_ceil(kernel.new)
            + 2 * (kernel.taps + kernel.orig)
            + 16;
        Ok(Stream {
            rs: Resampler::new(&kernel),
            model: vec![0.0; keep],
            model_start: -(keep as i64),
            keep,
            rows,
            next_frame,
            zero_row,
            worker,
            origin: None,
            gaps: VecDeque::new(),
            clock: CaptureClock::new(capture_rate as f64),
            mono: Vec::new(),
            produced: Vec::new(),
            gap_limit: gap_limit as i64,
            pruned_gap: 0,
            engine,
            kernel,
            channels,
            used,
            decoding,
            capture_rate,
        })
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    pub fn capture_rate(&self) -> u32 {
        self.capture_rate
    }

    /// Capture samples consumed so far, gaps included (internal numbering from 0).
    pub fn consumed(&self) -> i64 {
        self.rs.consumed()
    }

    /// The caller's index of the next expected sample.
    pub fn next_sample_index(&self) -> i64 {
        self.origin.unwrap_or(0) + self.consumed()
    }

    pub fn clock(&self) -> &CaptureClock {
        &self.clock
    }

    /// Total gap samples zero-filled so far.
    pub fn total_gap_samples(&self) -> i64 {
        self.gaps.iter().map(|(a, b)| b - a).sum::<i64>() + self.pruned_gap
    }

    fn model_end(&self) -> i64 {
        self.model_start + self.model.len() as i64
    }

    /// Pushes one block. Everything is checked before any state changes, so a rejected block
    /// leaves the stream exactly as it was.
    pub fn push(
        &mut self,
        block: Samples<'_>,
        first_sample_index: Option<i64>,
        capture_time: Option<f64>,
    ) -> Result<()> {
        self.mono.clear();
        downmix(
            block,
            self.channels,
            &self.used,
            self.decoding,
            &mut self.mono,
        )?;
        let expected = self.next_sample_index();
        let mut gap = 0i64;
        if let Some(fi) = first_sample_index {
            if fi < 0 {
                return Err(DspError::value(format!(
                    "first_sample_index={fi}: must be >= 0"
                )));
            }
            if self.origin.is_some() && fi < expected {
                return Err(DspError::value(format!(
                    "first_sample_index={fi} goes backwards or repeats: the next expected index \
                     is {expected}"
                )));
            }
            if self.origin.is_some() {
                gap = fi - expected;
            }
        }
        if let Some(t) = capture_time {
            if !t.is_finite() {
                return Err(DspError::value(format!(
                    "capture_time={t:?}: must be finite"
                )));
            }
            if let Some(last) = self.clock.last_time() {
                if t < last {
                    return Err(DspError::value(format!(
                        "capture_time={t:?} goes backwards (previous block: {last:?})"
                    )));
                }
            }
        }
        // Commit.
        if self.origin.is_none() {
            self.origin = Some(first_sample_index.unwrap_or(0));
        }
        let first = first_sample_index.unwrap_or(expected);
        if gap > 0 {
            let start = self.consumed();
            self.fill_zeros(gap);
            self.gaps.push_back((start, start + gap));
        }
        if let Some(t) = capture_time {
            self.clock.add(first as f64, t);
        }
        let mono = std::mem::take(&mut self.mono);
        self.feed(&mono);
        self.mono = mono;
        self.prune_gaps();
        Ok(())
    }

    fn fill_zeros(&mut self, gap: i64) {
        let mut left = gap;
        if gap > self.gap_limit {
            let skip = gap - self.gap_limit;
            self.rs.skip_zeros(&self.kernel, skip);
            let m = self.kernel.outputs_complete(self.rs.consumed());
            self.model.clear();
            self.model.resize(self.keep, 0.0);
            self.model_start = m - self.keep as i64;
            let cfg = &self.engine.cfg;
            self.next_frame = floor_div(m - cfg.n_fft as i64, cfg.hop as i64) + 1;
            for r in self.rows.chunks_exact_mut(self.zero_row.len()) {
                r.copy_from_slice(&self.zero_row);
            }
            left = self.gap_limit;
        }
        let zeros = vec![0.0f32; 65536.min(left as usize)];
        while left > 0 {
            let n = left.min(zeros.len() as i64) as usize;
            self.feed(&zeros[..n]);
            left -= n as i64;
        }
    }

    fn feed(&mut self, x: &[f32]) {
        self.produced.clear();
        self.rs.push(&self.kernel, x, &mut self.produced);
        self.model.extend_from_slice(&self.produced);
        let cfg = &self.engine.cfg;
        if !cfg.center {
            let (hop, n_fft, t) = (cfg.hop as i64, cfg.n_fft, cfg.n_frames as i64);
            let f = self.zero_row.len();
            let last = floor_div(self.model_end() - n_fft as i64, hop);
            if last >= self.next_frame {
                let first = self.next_frame.max(last - t + 1);
                for fr in first..=last {
                    let a = (fr * hop - self.model_start) as usize;
                    let slot = fr.rem_euclid(t) as usize;
                    let dst = &mut self.rows[slot * f..(slot + 1) * f];
                    self.engine
                        .frame(&mut self.worker, &self.model[a..a + n_fft], dst);
                }
                self.next_frame = last + 1;
            }
        }
        if self.model.len() > 2 * self.keep + 65536 {
            let drop = self.model.len() - self.keep;
            self.model.drain(..drop);
            self.model_start += drop as i64;
        }
    }

    fn capture_span(&self, m: i64) -> (f64, f64) {
        let (a, b) = window_span(&self.engine, m);
        let r = self.kernel.orig as f64 / self.kernel.new as f64;
        (a as f64 * r, b as f64 * r)
    }

    fn prune_gaps(&mut self) {
        // Keep every gap that a window inside the retained model samples can still overlap.
        let ca = self.model_start as f64 * self.kernel.orig as f64 / self.kernel.new as f64;
        while let Some(&(a, b)) = self.gaps.front() {
            if (b as f64) < ca {
                self.pruned_gap += b - a;
                self.gaps.pop_front();
            } else {
                break;
            }
        }
    }

    /// Writes the (T x F) spectrogram of the current window to `out`.
    pub fn window(&mut self, out: &mut [f32]) -> WindowInfo {
        let cfg = &self.engine.cfg;
        let f = self.zero_row.len();
        if cfg.center {
            let m = self.model_end();
            let a = (m - cfg.window_samples as i64 - self.model_start) as usize;
            let w = cfg.window_samples;
            self.engine
                .centred_window(&mut self.worker, &self.model[a..a + w], out);
        } else {
            let t = cfg.n_frames as i64;
            let last = self.next_frame - 1;
            for (j, fr) in (last - t + 1..=last).enumerate() {
                let slot = fr.rem_euclid(t) as usize;
                out[j * f..(j + 1) * f].copy_from_slice(&self.rows[slot * f..(slot + 1) * f]);
            }
            self.engine.finalize(out);
        }
        self.info(self.model_end(), self.consumed())
    }

    /// Real fraction and gap fill of the window ending at internal capture sample `n`
    /// (model end `m`).
    fn info(&self, m: i64, n: i64) -> WindowInfo {
        let (ca, cb) = self.capture_span(m);
        let len = (cb - ca).max(1e-12);
        let real_end = n as f64;
        let mut real = (cb.min(real_end) - ca.max(0.0)).max(0.0);
        let mut gap = 0.0;
        for &(a, b) in &self.gaps {
            gap += (cb.min(b as f64) - ca.max(a as f64)).max(0.0);
        }
        real = (real - gap).max(0.0);
        WindowInfo {
            end_sample: self.origin.unwrap_or(0) + n,
            real_fraction: (real / len).clamp(0.0, 1.0),
            gap_samples: gap.round() as i64,
        }
    }

    /// Whether the window ending at internal capture sample `n` lies in the retained samples.
    fn retained(&self, n: i64) -> bool {
        let m = self.kernel.outputs_complete(n);
        window_span(&self.engine, m).0 >= self.model_start && m <= self.model_end()
    }

    /// The earliest caller index (exclusive end) that `window_at` accepts now: windows that
    /// end between it and `next_sample_index()` lie inside the retained history.
    pub fn earliest_end_sample(&self) -> i64 {
        let (mut lo, mut hi) = (0i64, self.consumed());
        if self.retained(lo) {
            return self.origin.unwrap_or(0);
        }
        // retained() is monotonic in n: false up to some point, then true up to consumed().
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            if self.retained(mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        self.origin.unwrap_or(0) + hi
    }

    /// Writes the (T x F) spectrogram of the window ending at caller index `end_sample`
    /// (exclusive) to `out`: equal to `window` after being pushed only up to `end_sample`.
    /// The end must lie in `earliest_end_sample()..=next_sample_index()`.
    pub fn window_at(&mut self, end_sample: i64, out: &mut [f32]) -> Result<WindowInfo> {
        let next = self.next_sample_index();
        if end_sample == next {
            return Ok(self.window(out));
        }
        if end_sample > next {
            return Err(DspError::value(format!(
                "end_sample={end_sample}: after the newest pushed sample (the window can end at \
                 most at {next})"
            )));
        }
        let earliest = self.earliest_end_sample();
        if end_sample < earliest {
            return Err(DspError::value(format!(
                "end_sample={end_sample}: outside the retained history (windows can end at \
                 {earliest}..={next}; retain more history to reach further back)"
            )));
        }
        let n = end_sample - self.origin.unwrap_or(0);
        let m = self.kernel.outputs_complete(n);
        let cfg = &self.engine.cfg;
        if cfg.center {
            let w = cfg.window_samples;
            let a = (m - w as i64 - self.model_start) as usize;
            self.engine
                .centred_window(&mut self.worker, &self.model[a..a + w], out);
        } else {
            let (hop, n_fft, t) = (cfg.hop as i64, cfg.n_fft, cfg.n_frames as i64);
            let f = self.zero_row.len();
            let last = floor_div(m - n_fft as i64, hop);
            for (j, fr) in (last - t + 1..=last).enumerate() {
                let a = (fr * hop - self.model_start) as usize;
                self.engine.frame(
                    &mut self.worker,
                    &self.model[a..a + n_fft],
                    &mut out[j * f..(j + 1) * f],
                );
            }
            self.engine.finalize(out);
        }
        Ok(self.info(m, n))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spectrum::{Compression, Filterbank, MelScale, SpecConfig};

    fn cfg(center: bool) -> SpecConfig {
        SpecConfig {
            sample_rate: 16000,
            n_fft: 256,
            win_length: 200,
            hop: 64,
            n_frames: 20,
            center,
            reflect: true,
            window_samples: 1600,
            filterbank: Filterbank::Mel {
                n_mels: 24,
                f_min: 50.0,
                f_max: 7000.0,
                scale: MelScale::Slaney,
                slaney_norm: true,
            },
            compression: Compression::Db {
                amin: 1e-10,
                reference: 1.0,
                top_db: Some(80.0),
            },
            norm: Some((vec![-40.0; 24], vec![12.0; 24])),
            norm_eps: 1e-5,
        }
    }

    fn noise(n: usize, channels: usize) -> Vec<i16> {
        let mut s = 12345u64;
        (0..n * channels)
            .map(|i| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let env = if (i / channels) % 3000 < 1500 {
                    1.0
                } else {
                    0.05
                };
                (((s >> 40) as f64 / (1u64 << 24) as f64 - 0.5) * 20000.0 * env) as i16
            })
            .collect()
    }

    /// An unmasked int16 stream with default decoding.
    fn stream(
        engine: &Arc<Engine>,
        kernel: &Arc<ResampleKernel>,
        channels: usize,
        rate: u32,
        history: usize,
    ) -> Stream {
        Stream::new(
            engine.clone(),
            kernel.clone(),
            channels,
            rate,
            None,
            Decoding::default(),
            history,
        )
        .unwrap()
    }

    /// The batch reference: the one window of unmasked int16 `x` that ends at `end`.
    fn batch_window(
        engine: &Engine,
        kernel: &ResampleKernel,
        x: &[i16],
        channels: usize,
        end: i64,
        out: &mut [f32],
    ) {
        batch(
            engine,
            kernel,
            Samples::I16(x),
            channels,
            None,
            Decoding::default(),
            &[end],
            1,
            out,
        )
        .unwrap();
    }

    #[test]
    fn stream_equals_batch_with_odd_blocks_and_gaps() {
        for center in [false, true] {
            let engine = Arc::new(Engine::new(cfg(center)).unwrap());
            let kernel = Arc::new(ResampleKernel::new(32000, 16000, 6, 0.99).unwrap());
            let x = noise(20000, 2);
            let mut st = stream(&engine, &kernel, 2, 32000, 0);
            // Pushed stream: blocks with gaps; build the zero-filled reference alongside.
            let mut filled: Vec<i16> = Vec::new();
            let mut pos = 0usize;
            let mut idx = 0i64;
            let sizes = [1usize, 1067, 13, 500, 2999, 7];
            let mut k = 0;
            let (t, f) = (engine.cfg.n_frames, engine.n_bins());
            let mut out = vec![0.0f32; t * f];
            while pos < 20000 {
                let n = sizes[k % sizes.len()].min(20000 - pos);
                let gap = if k % 4 == 3 { 37 + k as i64 * 11 } else { 0 };
                idx += gap;
                filled.extend(std::iter::repeat_n(0i16, gap as usize * 2));
                let blk = &x[pos * 2..(pos + n) * 2];
                st.push(Samples::I16(blk), Some(idx), None).unwrap();
                filled.extend_from_slice(blk);
                idx += n as i64;
                pos += n;
                k += 1;
                let info = st.window(&mut out);
                assert_eq!(info.end_sample, idx);
                let mut want = vec![0.0f32; t * f];
                batch_window(&engine, &kernel, &filled, 2, idx, &mut want);
                assert_eq!(out, want, "center={center} block {k}");
            }
        }
    }

    #[test]
    fn long_gap_is_skipped_exactly() {
        let engine = Arc::new(Engine::new(cfg(false)).unwrap());
        let kernel = Arc::new(ResampleKernel::new(48000, 16000, 6, 0.99).unwrap());
        let x = noise(4000, 1);
        let mut st = stream(&engine, &kernel, 1, 48000, 0);
        st.push(Samples::I16(&x[..2000]), Some(0), Some(0.0))
            .unwrap();
        st.push(Samples::I16(&x[2000..]), Some(200_000), Some(4.0))
            .unwrap();
        let (t, f) = (engine.cfg.n_frames, engine.n_bins());
        let mut out = vec![0.0f32; t * f];
        let info = st.window(&mut out);
        let mut filled = x[..2000].to_vec();
        filled.resize(200_000, 0);
        filled.extend_from_slice(&x[2000..]);
        let mut want = vec![0.0f32; t * f];
        batch_window(&engine, &kernel, &filled, 1, filled.len() as i64, &mut want);
        assert_eq!(out, want);
        assert_eq!(info.end_sample, 202_000);
        assert!(
            info.real_fraction < 0.46 && info.real_fraction > 0.4,
            "{}",
            info.real_fraction
        );
        assert_eq!(st.total_gap_samples(), 198_000);
        // Rejected blocks leave the state unchanged.
        assert!(st
            .push(Samples::I16(&x[..10]), Some(201_999), None)
            .is_err());
        assert!(st.push(Samples::I16(&x[..10]), None, Some(3.0)).is_err());
        assert!(st.push(Samples::I16(&[]), None, None).is_err());
        let info2 = st.window(&mut out);
        assert_eq!(info2, info);
        assert_eq!(out, want);
    }

    #[test]
    fn window_at_equals_batch_inside_history() {
        for center in [false, true] {
            let engine = Arc::new(Engine::new(cfg(center)).unwrap());
            let kernel = Arc::new(ResampleKernel::new(32000, 16000, 6, 0.99).unwrap());
            let x = noise(170_000, 2);
            let mut st = stream(&engine, &kernel, 2, 32000, 4000);
            // A gap at 9000 so that real_fraction is checked on earlier windows too.
            st.push(Samples::I16(&x[..2 * 9000]), Some(0), None)
                .unwrap();
            st.push(Samples::I16(&x[2 * 9000..]), Some(9500), None)
                .unwrap();
            let mut filled = x[..2 * 9000].to_vec();
            filled.extend(std::iter::repeat_n(0i16, 2 * 500));
            filled.extend_from_slice(&x[2 * 9000..]);
            let next = st.next_sample_index();
            assert_eq!(next, 170_500);
            let earliest = st.earliest_end_sample();
            assert!(earliest > 0, "old samples must have been dropped");
            // At least the requested history (4000 model samples = 8000 capture samples).
            assert!(next - earliest >= 8000, "{earliest}");
            let (t, f) = (engine.cfg.n_frames, engine.n_bins());
            let mut out = vec![0.0f32; t * f];
            let mut want = vec![0.0f32; t * f];
            for end in [
                next,
                next - 1,
                next - 317,
                next - 2000,
                earliest + 1,
                earliest,
            ] {
                let info = st.window_at(end, &mut out).unwrap();
                batch_window(
                    &engine,
                    &kernel,
                    &filled[..2 * end as usize],
                    2,
                    end,
                    &mut want,
                );
                assert_eq!(out, want, "center={center} end={end}");
                assert_eq!(info.end_sample, end);
                // The reference: a stream pushed only up to `end`.
                let mut r = stream(&engine, &kernel, 2, 32000, 0);
                let cut = (end as usize).min(9000);
                r.push(Samples::I16(&x[..2 * cut]), Some(0), None).unwrap();
                if end > 9500 {
                    r.push(
                        Samples::I16(&filled[2 * 9500..2 * end as usize]),
                        Some(9500),
                        None,
                    )
                    .unwrap();
                }
                let mut o2 = vec![0.0f32; t * f];
                let i2 = r.window(&mut o2);
                assert_eq!(info, i2, "center={center} end={end}");
            }
            let e = st.window_at(earliest - 1, &mut out).unwrap_err();
            assert!(e.message.contains(&format!("end_sample={}", earliest - 1)));
            let e = st.window_at(next + 1, &mut out).unwrap_err();
            assert!(e.message.contains(&format!("end_sample={}", next + 1)));
        }
    }

    #[test]
    fn batch_rejects_bad_ends() {
        let engine = Engine::new(cfg(false)).unwrap();
        let kernel = ResampleKernel::new(16000, 16000, 6, 0.99).unwrap();
        let x = vec![0.0f32; 100];
        let mut out = vec![0.0; 20 * 24];
        let e = batch(
            &engine,
            &kernel,
            Samples::F32(&x),
            1,
            None,
            Decoding::default(),
            &[101],
            1,
            &mut out,
        )
        .unwrap_err();
        assert!(e.message.contains("end_samples[0]=101"));
    }
}
