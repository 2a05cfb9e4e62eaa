//! Decoding of interleaved capture blocks and the channel mean.

use crate::error::{DspError, Result};

/// A borrowed interleaved capture block, (frames, channels) in row-major order.
#[derive(Debug, Clone, Copy)]
pub enum Samples<'a> {
    I16(&'a [i16]),
    U16(&'a [u16]),
    I32(&'a [i32]),
    F32(&'a [f32]),
}

impl Samples<'_> {
    /// Number of scalar values (frames x channels).
    pub fn len(&self) -> usize {
        match self {
            Samples::I16(s) => s.len(),
            Samples::U16(s) => s.len(),
            Samples::I32(s) => s.len(),
            Samples::F32(s) => s.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The numpy name of the dtype, for messages.
    pub fn dtype_name(&self) -> &'static str {
        match self {
            Samples::I16(_) => "int16",
            Samples::U16(_) => "uint16",
            Samples::I32(_) => "int32",
            Samples::F32(_) => "float32",
        }
    }
}

/// How raw values become floats: int16 / 32768, int32 / 2^31, float32 as is, and uint16 from an
/// ADC as (x - bias) / scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decoding {
    pub adc_bias: f32,
    pub adc_scale: f32,
}

impl Default for Decoding {
    fn default() -> Self {
        Decoding {
            adc_bias: 2061.0,
            adc_scale: 2400.0,
        }
    }
}

/// Channel selection: which channels enter the mean (a dead microphone can be left out).
pub fn validate_mask(channels: usize, mask: Option<&[bool]>) -> Result<Vec<usize>> {
    if channels == 0 {
        return Err(DspError::value("channels=0: need at least one channel"));
    }
    match mask {
        None => Ok((0..channels).collect()),
        Some(m) => {
            if m.len() != channels {
                return Err(DspError::value(format!(
                    "channel_mask has {} entries, expected one per channel ({channels})",
                    m.len()
                )));
            }
            let used: Vec<usize> = (0..channels).filter(|&c| m[c]).collect();
            if used.is_empty() {
                return Err(DspError::value(
                    "channel_mask leaves out every channel: at least one must be used",
                ));
            }
            Ok(used)
        }
    }
}

#[inline(always)]
fn mean_fixed<T: Copy, const N: usize>(
    data: &[T],
    dst: &mut [f32],
    inv: f32,
    conv: &impl Fn(T) -> f32,
) {
    for (o, row) in dst.iter_mut().zip(data.chunks_exact(N)) {
        let mut acc = 0.0f32;
        for &v in &row[..N] {
            acc += conv(v);
        }
        *o = acc * inv;
    }
}

#[inline(always)]
fn mean_into<T: Copy>(
    data: &[T],
    channels: usize,
    used: &[usize],
    out: &mut Vec<f32>,
    conv: impl Fn(T) -> f32,
) {
    let frames = data.len() / channels;
    let inv = 1.0 / used.len() as f32;
    let start = out.len();
    out.resize(start + frames, 0.0);
    let dst = &mut out[start..];
    if used.len() == channels {
        match channels {
            1 => mean_fixed::<T, 1>(data, dst, inv, &conv),
            2 => mean_fixed::<T, 2>(data, dst, inv, &conv),
            4 => mean_fixed::<T, 4>(data, dst, inv, &conv),
            8 => mean_fixed::<T, 8>(data, dst, inv, &conv),
            _ => {
                for (o, row) in dst.iter_mut().zip(data.chunks_exact(channels)) {
                    let mut acc = 0.0f32;
                    for &v in row {
                        acc += conv(v);
                    }
                    *o = acc * inv;
                }
            }
        }
    } else {
        for (o, row) in dst.iter_mut().zip(data.chunks_exact(channels)) {
            let mut acc = 0.0f32;
            for &c in used {
                acc += conv(row[c]);
            }
            *o = acc * inv;
        }
    }
}

/// Mean of 4-channel int16 frames with AVX2: `madd` sums channel pairs exactly in i32, `hadd`
/// the pairs; the same integers, hence the same floats, as the scalar loop. Returns the number
/// of frames done (a multiple of 8; the caller does the rest).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sum4_i16_avx2(d: &[i16], dst: &mut [f32], scale: f32) -> usize {
    use std::arch::x86_64::*;
    let frames = dst.len().min(d.len() / 4);
    let ones = _mm256_set1_epi16(1);
    let sc = _mm256_set1_ps(scale);
    let mut i = 0;
    while i + 8 <= frames {
        // SAFETY: frames i..i+8 are 32 values of `d` from i*4, and 8 slots of `dst` from i.
        unsafe {
            let p = d.as_ptr().add(i * 4) as *const __m256i;
            let a = _mm256_madd_epi16(_mm256_loadu_si256(p), ones);
            let b = _mm256_madd_epi16(_mm256_loadu_si256(p.add(1)), ones);
            // Per 128-bit lane: [f0 f1 f4 f5 | f2 f3 f6 f7]; reorder the 64-bit halves.
            let h = _mm256_permute4x64_epi64(_mm256_hadd_epi32(a, b), 0xD8);
            let f = _mm256_mul_ps(_mm256_cvtepi32_ps(h), sc);
            _mm256_storeu_ps(dst.as_mut_ptr().add(i), f);
        }
        i += 8;
    }
    i
}

/// Decodes an interleaved block and appends the mean of the used channels to `out`.
/// Fails (leaving `out` as it was) on a length that is not a multiple of `channels`, on an empty
/// block and on NaN or Inf samples.
pub fn downmix(
    samples: Samples<'_>,
    channels: usize,
    used: &[usize],
    decoding: Decoding,
    out: &mut Vec<f32>,
) -> Result<()> {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked above); same operations, same results.
        return unsafe { downmix_avx2(samples, channels, used, decoding, out) };
    }
    downmix_impl(samples, channels, used, decoding, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn downmix_avx2(
    samples: Samples<'_>,
    channels: usize,
    used: &[usize],
    decoding: Decoding,
    out: &mut Vec<f32>,
) -> Result<()> {
    downmix_impl(samples, channels, used, decoding, out)
}

#[inline(always)]
fn downmix_impl(
    samples: Samples<'_>,
    channels: usize,
    used: &[usize],
    decoding: Decoding,
    out: &mut Vec<f32>,
) -> Result<()> {
    if channels == 0 || used.is_empty() {
        return Err(DspError::value("channels=0: need at least one channel"));
    }
    if samples.is_empty() {
        return Err(DspError::value(
            "block is empty: it must hold at least one frame",
        ));
    }
    if !samples.len().is_multiple_of(channels) {
        return Err(DspError::value(format!(
            "block holds {} values, not a whole number of {channels}-channel frames",
            samples.len()
        )));
    }
    let start = out.len();
    match samples {
        Samples::I16(d) if used.len() == channels && channels <= 256 => {
            // Integer sum first: exact, and bit-identical to summing v / 32768 in f32 (every
            // partial sum is exactly representable), but much faster.
            let frames = d.len() / channels;
            let scale = (1.0 / 32768.0) * (1.0 / channels as f32);
            out.resize(start + frames, 0.0);
            let dst = &mut out[start..];
            match channels {
                4 => {
                    let mut done = 0;
                    #[cfg(target_arch = "x86_64")]
                    if std::is_x86_feature_detected!("avx2") {
                        // SAFETY: AVX2 is available (checked); the function reads and writes
                        // within `d` and `dst` only.
                        done = unsafe { sum4_i16_avx2(d, dst, scale) };
                    }
                    let (dst, d) = (&mut dst[done..], &d[done * 4..]);
                    for (o, r) in dst.iter_mut().zip(d.chunks_exact(4)) {
                        let s = r[0] as i32 + r[1] as i32 + r[2] as i32 + r[3] as i32;
                        *o = s as f32 * scale;
                    }
                }
                _ => {
                    for (o, r) in dst.iter_mut().zip(d.chunks_exact(channels)) {
                        let s: i32 = r.iter().map(|&v| v as i32).sum();
                        *o = s as f32 * scale;
                    }
                }
            }
        }
        Samples::I16(d) => mean_into(d, channels, used, out, |v| v as f32 * (1.0 / 32768.0)),
        Samples::I32(d) => mean_into(d, channels, used, out, |v| v as f32 * (1.0 / 2147483648.0)),
        Samples::U16(d) => {
            let bias = decoding.adc_bias;
            let inv = 1.0 / decoding.adc_scale;
            mean_into(d, channels, used, out, |v| (v as f32 - bias) * inv)
        }
        Samples::F32(d) => {
            if let Some(pos) = d.iter().position(|v| !v.is_finite()) {
                return Err(DspError::value(format!(
                    "block holds a non-finite sample ({}) at frame {}, channel {}",
                    d[pos],
                    pos / channels,
                    pos % channels
                )));
            }
            mean_into(d, channels, used, out, |v| v)
        }
    }
    let may_overflow = matches!(samples, Samples::U16(_));
    if !may_overflow {
        return Ok(());
    }
    if let Some(pos) = out[start..].iter().position(|v| !v.is_finite()) {
        let bad = out[start + pos];
        out.truncate(start);
        return Err(DspError::value(format!(
            "block decodes to a non-finite value ({bad}) at frame {pos}: check adc_scale"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int16_mean_and_mask() {
        let data: Vec<i16> = vec![16384, -16384, 0, 32767, 8192, 8192, 8192, 8192];
        let used = validate_mask(4, None).unwrap();
        let mut out = Vec::new();
        downmix(Samples::I16(&data), 4, &used, Decoding::default(), &mut out).unwrap();
        assert_eq!(out.len(), 2);
        assert!((out[0] - (32767.0 / 32768.0) / 4.0).abs() < 1e-7);
        assert!((out[1] - 0.25).abs() < 1e-7);
        let used = validate_mask(4, Some(&[true, true, true, false])).unwrap();
        out.clear();
        downmix(Samples::I16(&data), 4, &used, Decoding::default(), &mut out).unwrap();
        assert!((out[0] - 0.0).abs() < 1e-7);
    }

    #[test]
    fn four_channel_int16_fast_path_is_exact() {
        let data: Vec<i16> = (0..4 * 1003)
            .map(|i| ((i as i64 * 7919 + 13) % 65536 - 32768) as i16)
            .collect();
        let used = validate_mask(4, None).unwrap();
        let mut out = Vec::new();
        downmix(Samples::I16(&data), 4, &used, Decoding::default(), &mut out).unwrap();
        for (i, r) in data.chunks_exact(4).enumerate() {
            let want = r.iter().map(|&v| v as f32 / 32768.0).sum::<f32>() * 0.25;
            assert_eq!(out[i], want, "frame {i}");
        }
    }

    #[test]
    fn uint16_bias_scale() {
        let data: Vec<u16> = vec![2061, 4461];
        let used = validate_mask(1, None).unwrap();
        let mut out = Vec::new();
        downmix(Samples::U16(&data), 1, &used, Decoding::default(), &mut out).unwrap();
        assert_eq!(out, vec![0.0, 1.0]);
    }

    #[test]
    fn rejects_bad_blocks() {
        let used = validate_mask(2, None).unwrap();
        let mut out = vec![1.0];
        let e = downmix(
            Samples::F32(&[0.0, f32::NAN]),
            2,
            &used,
            Decoding::default(),
            &mut out,
        );
        assert!(e.unwrap_err().message.contains("non-finite"));
        assert_eq!(out, vec![1.0]);
        assert!(downmix(Samples::F32(&[]), 2, &used, Decoding::default(), &mut out).is_err());
        assert!(downmix(
            Samples::F32(&[0.0; 3]),
            2,
            &used,
            Decoding::default(),
            &mut out
        )
        .is_err());
        assert!(validate_mask(2, Some(&[false, false])).is_err());
        assert!(validate_mask(2, Some(&[true])).is_err());
    }
}
