//! Thin pyo3 binding of `ht_dsp` as `ht_service._native`: converts numpy arrays and errors,
//! releases the GIL around the work, and never lets a panic cross into Python.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use ht_dsp::{
    batch, resample_full, Compression, Decoding, DspError, Engine, ErrorKind, Filterbank, KeepWarm,
    MelScale, ResampleKernel, Resampler, Samples, SpecConfig, Stream,
};
use numpy::ndarray::{Array1, Array3, Array4};
use numpy::{
    IntoPyArray, PyArray1, PyArray3, PyArray4, PyReadonlyArray1, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

fn to_py(e: DspError) -> PyErr {
    match e.kind {
        ErrorKind::Value => PyValueError::new_err(e.message),
        ErrorKind::Type => PyTypeError::new_err(e.message),
    }
}

/// A borrowed capture block of one of the supported dtypes, shape (frames, channels).
enum Block<'py> {
    I16(PyReadonlyArray2<'py, i16>),
    U16(PyReadonlyArray2<'py, u16>),
    I32(PyReadonlyArray2<'py, i32>),
    F32(PyReadonlyArray2<'py, f32>),
}

impl<'py> Block<'py> {
    fn extract(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<Self> {
        if let Ok(a) = obj.extract::<PyReadonlyArray2<'py, i16>>() {
            return Ok(Block::I16(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArray2<'py, u16>>() {
            return Ok(Block::U16(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArray2<'py, i32>>() {
            return Ok(Block::I32(a));
        }
        if let Ok(a) = obj.extract::<PyReadonlyArray2<'py, f32>>() {
            return Ok(Block::F32(a));
        }
        Err(PyTypeError::new_err(format!(
            "{name}: expected a 2-D numpy array of int16, uint16, int32 or float32, got {}",
            obj.get_type().name()?
        )))
    }

    fn channels(&self) -> usize {
        match self {
            Block::I16(a) => a.shape()[1],
            Block::U16(a) => a.shape()[1],
            Block::I32(a) => a.shape()[1],
            Block::F32(a) => a.shape()[1],
        }
    }

    fn samples(&self, name: &str) -> PyResult<Samples<'_>> {
        let err = |_| PyValueError::new_err(format!("{name}: the array must be C-contiguous"));
        Ok(match self {
            Block::I16(a) => Samples::I16(a.as_slice().map_err(err)?),
            Block::U16(a) => Samples::U16(a.as_slice().map_err(err)?),
            Block::I32(a) => Samples::I32(a.as_slice().map_err(err)?),
            Block::F32(a) => Samples::F32(a.as_slice().map_err(err)?),
        })
    }
}

/// The compiled form of a `FrontendConfig`: window, FFT plan and filterbank, plus a cache of
/// resampling filters per capture rate.
#[pyclass(module = "ht_service._native", frozen)]
struct NativeConfig {
    engine: Arc<Engine>,
    decoding: Decoding,
    lowpass_filter_width: u32,
    rolloff: f64,
    kernels: Mutex<HashMap<u32, Arc<ResampleKernel>>>,
}

impl NativeConfig {
    fn kernel(&self, rate: u32) -> PyResult<Arc<ResampleKernel>> {
        if let Ok(map) = self.kernels.lock() {
            if let Some(k) = map.get(&rate) {
                return Ok(k.clone());
            }
        }
        let k = Arc::new(
            ResampleKernel::new(
                rate,
                self.engine.cfg.sample_rate,
                self.lowpass_filter_width,
                self.rolloff,
            )
            .map_err(to_py)?,
        );
        if let Ok(mut map) = self.kernels.lock() {
            map.insert(rate, k.clone());
        }
        Ok(k)
    }
}

fn positive_u32(v: i64, name: &str) -> PyResult<u32> {
    u32::try_from(v)
        .ok()
        .filter(|&x| x > 0)
        .ok_or_else(|| PyValueError::new_err(format!("{name}={v}: must be a positive integer")))
}

fn nonneg_usize(v: i64, name: &str) -> PyResult<usize> {
    usize::try_from(v)
        .map_err(|_| PyValueError::new_err(format!("{name}={v}: must be a non-negative integer")))
}

#[pymethods]
impl NativeConfig {
    #[new]
    #[pyo3(signature = (*, model_rate_hz, n_fft, win_length, hop_length, n_frames, center,
        pad_mode, window_samples, filterbank, n_mels, f_min, f_max, mel_scale, mel_norm,
        compression, amin, reference, top_db, log_eps, norm_mean, norm_std, norm_eps, adc_bias,
        adc_scale, lowpass_filter_width, rolloff))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        model_rate_hz: i64,
        n_fft: i64,
        win_length: i64,
        hop_length: i64,
        n_frames: i64,
        center: bool,
        pad_mode: &str,
        window_samples: i64,
        filterbank: &str,
        n_mels: i64,
        f_min: f64,
        f_max: f64,
        mel_scale: &str,
        mel_norm: Option<&str>,
        compression: &str,
        amin: f64,
        reference: f64,
        top_db: Option<f64>,
        log_eps: f64,
        norm_mean: Option<Vec<f32>>,
        norm_std: Option<Vec<f32>>,
        norm_eps: f64,
        adc_bias: f64,
        adc_scale: f64,
        lowpass_filter_width: i64,
        rolloff: f64,
    ) -> PyResult<Self> {
        let bad = |m: String| Err(PyValueError::new_err(m));
        let reflect = match pad_mode {
            "reflect" => true,
            "constant" => false,
            other => {
                return bad(format!(
                    "pad_mode={other:?}: must be 'reflect' or 'constant'"
                ))
            }
        };
        let scale = match mel_scale {
            "htk" => MelScale::Htk,
            "slaney" => MelScale::Slaney,
            other => return bad(format!("mel_scale={other:?}: must be 'htk' or 'slaney'")),
        };
        let slaney_norm = match mel_norm {
            None => false,
            Some("slaney") => true,
            Some(other) => return bad(format!("mel_norm={other:?}: must be None or 'slaney'")),
        };
        let fb = match filterbank {
            "mel" => Filterbank::Mel {
                n_mels: nonneg_usize(n_mels, "n_mels")?,
                f_min,
                f_max,
                scale,
                slaney_norm,
            },
            "avid_pairs" => Filterbank::AvidPairs,
            other => {
                return bad(format!(
                    "filterbank={other:?}: must be 'mel' or 'avid_pairs'"
                ))
            }
        };
        let comp = match compression {
            "db" => Compression::Db {
                amin: amin as f32,
                reference: reference as f32,
                top_db: top_db.map(|t| t as f32),
            },
            "ln" => Compression::Ln {
                eps: log_eps as f32,
            },
            other => return bad(format!("compression={other:?}: must be 'db' or 'ln'")),
        };
        let norm = match (norm_mean, norm_std) {
            (None, None) => None,
            (Some(m), Some(s)) => Some((m, s)),
            _ => return bad("norm_mean and norm_std must both be given or both be None".into()),
        };
        if !(adc_scale.is_finite() && adc_scale != 0.0) {
            return bad(format!(
                "adc_scale={adc_scale}: must be finite and non-zero"
            ));
        }
        if !adc_bias.is_finite() {
            return bad(format!("adc_bias={adc_bias}: must be finite"));
        }
        let cfg = SpecConfig {
            sample_rate: positive_u32(model_rate_hz, "model_rate_hz")?,
            n_fft: nonneg_usize(n_fft, "n_fft")?,
            win_length: nonneg_usize(win_length, "win_length")?,
            hop: nonneg_usize(hop_length, "hop_length")?,
            n_frames: nonneg_usize(n_frames, "n_frames")?,
            center,
            reflect,
            window_samples: nonneg_usize(window_samples, "window_samples")?,
            filterbank: fb,
            compression: comp,
            norm,
            norm_eps: norm_eps as f32,
        };
        let lpw = positive_u32(lowpass_filter_width, "lowpass_filter_width")?;
        if !(rolloff > 0.0 && rolloff <= 1.0) {
            return bad(format!("rolloff={rolloff}: must be in (0, 1]"));
        }
        let engine = Engine::new(cfg).map_err(to_py)?;
        Ok(NativeConfig {
            engine: Arc::new(engine),
            decoding: Decoding {
                adc_bias: adc_bias as f32,
                adc_scale: adc_scale as f32,
            },
            lowpass_filter_width: lpw,
            rolloff,
            kernels: Mutex::new(HashMap::new()),
        })
    }

    #[getter]
    fn n_bins(&self) -> usize {
        self.engine.n_bins()
    }

    #[getter]
    fn n_frames(&self) -> usize {
        self.engine.cfg.n_frames
    }

    /// Model-rate samples one window covers.
    #[getter]
    fn span_samples(&self) -> usize {
        self.engine.cfg.span()
    }

    /// Capture samples the resampler holds back at `rate` (its support to the right).
    fn resampler_delay(&self, rate: i64) -> PyResult<(usize, usize, usize)> {
        let k = self.kernel(positive_u32(rate, "rate")?)?;
        Ok((k.orig, k.new, k.width))
    }

    /// Model-rate samples complete once `n` capture samples at `rate` have arrived.
    fn model_samples_complete(&self, rate: i64, n: i64) -> PyResult<i64> {
        Ok(self
            .kernel(positive_u32(rate, "rate")?)?
            .outputs_complete(n))
    }
}

/// Spectrograms (N, 1, T, F) of the windows of one recording ending at `ends`.
#[pyfunction]
#[pyo3(signature = (config, samples, rate, ends, channel_mask=None, threads=1))]
fn spectrogram_batch<'py>(
    py: Python<'py>,
    config: &NativeConfig,
    samples: &Bound<'py, PyAny>,
    rate: i64,
    ends: PyReadonlyArray1<'py, i64>,
    channel_mask: Option<Vec<bool>>,
    threads: usize,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    let block = Block::extract(samples, "samples")?;
    let channels = block.channels();
    let data = block.samples("samples")?;
    let ends = ends
        .as_slice()
        .map_err(|_| PyValueError::new_err("end_samples: must be C-contiguous"))?;
    let kernel = config.kernel(positive_u32(rate, "rate")?)?;
    let engine = config.engine.clone();
    let (t, f) = (engine.cfg.n_frames, engine.n_bins());
    let decoding = config.decoding;
    let mask = channel_mask.as_deref();
    let out = py.detach(|| {
        let mut out = vec![0.0f32; ends.len() * t * f];
        batch(
            &engine, &kernel, data, channels, mask, decoding, ends, threads, &mut out,
        )
        .map(|_| out)
    });
    let out = out.map_err(to_py)?;
    let arr = Array4::from_shape_vec((ends.len(), 1, t, f), out)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// One-shot resampling of a mono float32 signal (torchaudio's `functional.resample`).
#[pyfunction]
#[pyo3(signature = (x, orig_freq, new_freq, lowpass_filter_width=6, rolloff=0.99))]
fn resample<'py>(
    py: Python<'py>,
    x: PyReadonlyArray1<'py, f32>,
    orig_freq: i64,
    new_freq: i64,
    lowpass_filter_width: i64,
    rolloff: f64,
) -> PyResult<Bound<'py, PyArray1<f32>>> {
    let kernel = ResampleKernel::new(
        positive_u32(orig_freq, "orig_freq")?,
        positive_u32(new_freq, "new_freq")?,
        positive_u32(lowpass_filter_width, "lowpass_filter_width")?,
        rolloff,
    )
    .map_err(to_py)?;
    let xs = x
        .as_slice()
        .map_err(|_| PyValueError::new_err("x: must be C-contiguous"))?;
    let y = py.detach(|| resample_full(&kernel, xs));
    Ok(Array1::from_vec(y).into_pyarray(py))
}

/// A streaming resampler for a mono float32 signal (torchaudio's filter, state carried).
#[pyclass(module = "ht_service._native")]
struct NativeResampler {
    kernel: ResampleKernel,
    state: Resampler,
}

#[pymethods]
impl NativeResampler {
    #[new]
    #[pyo3(signature = (orig_freq, new_freq, lowpass_filter_width=6, rolloff=0.99))]
    fn new(
        orig_freq: i64,
        new_freq: i64,
        lowpass_filter_width: i64,
        rolloff: f64,
    ) -> PyResult<Self> {
        let kernel = ResampleKernel::new(
            positive_u32(orig_freq, "orig_freq")?,
            positive_u32(new_freq, "new_freq")?,
            positive_u32(lowpass_filter_width, "lowpass_filter_width")?,
            rolloff,
        )
        .map_err(to_py)?;
        let state = Resampler::new(&kernel);
        Ok(NativeResampler { kernel, state })
    }

    /// Pushes a block; returns the outputs it completed.
    fn push<'py>(
        &mut self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let xs = x
            .as_slice()
            .map_err(|_| PyValueError::new_err("x: must be C-contiguous"))?;
        if let Some(v) = xs.iter().find(|v| !v.is_finite()) {
            return Err(PyValueError::new_err(format!(
                "x holds a non-finite sample ({v})"
            )));
        }
        let mut out = Vec::new();
        self.state.push(&self.kernel, xs, &mut out);
        Ok(Array1::from_vec(out).into_pyarray(py))
    }

    /// Ends the signal (zero padding like torchaudio) and resets; returns the last outputs.
    fn finish<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        let mut out = Vec::new();
        self.state.finish(&self.kernel, &mut out);
        Array1::from_vec(out).into_pyarray(py)
    }

    /// Input samples consumed since the start (or the last finish).
    #[getter]
    fn consumed(&self) -> i64 {
        self.state.consumed()
    }
}

/// Streaming state of one capture stream (see `ht_service.frontend.StreamingFrontend`).
#[pyclass(module = "ht_service._native")]
struct NativeStream {
    inner: Stream,
    t: usize,
    f: usize,
}

#[pymethods]
impl NativeStream {
    #[new]
    #[pyo3(signature = (config, channels, rate, channel_mask=None, history=0))]
    fn new(
        config: &NativeConfig,
        channels: i64,
        rate: i64,
        channel_mask: Option<Vec<bool>>,
        history: i64,
    ) -> PyResult<Self> {
        let history = nonneg_usize(history, "history")?;
        let rate = positive_u32(rate, "rate")?;
        let channels = usize::try_from(channels)
            .ok()
            .filter(|&c| c > 0)
            .ok_or_else(|| {
                PyValueError::new_err(format!("channels={channels}: must be a positive integer"))
            })?;
        let kernel = config.kernel(rate)?;
        let inner = Stream::new(
            config.engine.clone(),
            kernel,
            channels,
            rate,
            channel_mask.as_deref(),
            config.decoding,
            history,
        )
        .map_err(to_py)?;
        Ok(NativeStream {
            inner,
            t: config.engine.cfg.n_frames,
            f: config.engine.n_bins(),
        })
    }

    #[pyo3(signature = (block, first_sample_index=None, capture_time=None))]
    fn push(
        &mut self,
        py: Python<'_>,
        block: &Bound<'_, PyAny>,
        first_sample_index: Option<i64>,
        capture_time: Option<f64>,
    ) -> PyResult<()> {
        let b = Block::extract(block, "block")?;
        if b.channels() != self.inner.channels() {
            return Err(PyValueError::new_err(format!(
                "block has {} channels, the stream has {}",
                b.channels(),
                self.inner.channels()
            )));
        }
        let data = b.samples("block")?;
        let inner = &mut self.inner;
        py.detach(|| inner.push(data, first_sample_index, capture_time))
            .map_err(to_py)
    }

    /// (spectrogram (1, T, F), end_sample, real_fraction, gap_samples) of the window ending at
    /// `end_sample` (default: everything pushed).
    #[allow(clippy::type_complexity)]
    #[pyo3(signature = (end_sample=None))]
    fn window<'py>(
        &mut self,
        py: Python<'py>,
        end_sample: Option<i64>,
    ) -> PyResult<(Bound<'py, PyArray3<f32>>, i64, f64, i64)> {
        let mut out = vec![0.0f32; self.t * self.f];
        let info = match end_sample {
            None => self.inner.window(&mut out),
            Some(e) => {
                let inner = &mut self.inner;
                let buf = &mut out;
                py.detach(|| inner.window_at(e, buf)).map_err(to_py)?
            }
        };
        let arr = Array3::from_shape_vec((1, self.t, self.f), out)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok((
            arr.into_pyarray(py),
            info.end_sample,
            info.real_fraction,
            info.gap_samples,
        ))
    }

    #[getter]
    fn next_sample_index(&self) -> i64 {
        self.inner.next_sample_index()
    }

    #[getter]
    fn earliest_end_sample(&self) -> i64 {
        self.inner.earliest_end_sample()
    }

    #[getter]
    fn total_gap_samples(&self) -> i64 {
        self.inner.total_gap_samples()
    }

    #[getter]
    fn fitted_rate_hz(&self) -> f64 {
        self.inner.clock().rate()
    }

    #[getter]
    fn clock_observations(&self) -> u64 {
        self.inner.clock().observations()
    }

    fn time_of_sample(&self, n: f64) -> Option<f64> {
        self.inner.clock().time_of_sample(n)
    }

    fn sample_at_time(&self, t: f64) -> Option<f64> {
        self.inner.clock().sample_at_time(t)
    }
}

/// Idle-priority spinner threads that keep the CPUs busy between a robot's ticks (see
/// `ht_dsp::warm`); `ht_service.server.warm` starts them while streaming sessions are open.
#[pyclass(module = "ht_service._native", frozen)]
struct NativeKeepWarm {
    inner: KeepWarm,
}

#[pymethods]
impl NativeKeepWarm {
    #[new]
    fn new(py: Python<'_>, threads: i64) -> PyResult<Self> {
        let n = nonneg_usize(threads, "threads")?;
        let inner = py.detach(|| KeepWarm::start(n)).map_err(to_py)?;
        Ok(NativeKeepWarm { inner })
    }

    /// Tells every thread to end, without waiting for them (idempotent).
    fn stop(&self) {
        self.inner.stop();
    }

    /// Spinner threads that have not ended yet.
    #[getter]
    fn threads(&self) -> usize {
        self.inner.threads()
    }

    /// Rounds of work done so far (grows only while CPU time is otherwise idle).
    #[getter]
    fn rounds(&self) -> u64 {
        self.inner.rounds()
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeConfig>()?;
    m.add_class::<NativeStream>()?;
    m.add_class::<NativeResampler>()?;
    m.add_class::<NativeKeepWarm>()?;
    m.add_function(wrap_pyfunction!(spectrogram_batch, m)?)?;
    m.add_function(wrap_pyfunction!(resample, m)?)?;
    Ok(())
}
