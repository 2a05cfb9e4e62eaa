//! Times the stages of the paper16k path (run: cargo run --release --example profile).
use ht_dsp::*;
use std::time::Instant;

fn main() {
    let cfg = SpecConfig::paper16k();
    let e = Engine::new(cfg).unwrap();
    let mut w = e.worker();
    let x: Vec<f32> = (0..1024)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let mut out = vec![0.0f32; 128];
    let best = best_of(400, 50, || e.frame(&mut w, &x, &mut out));
    println!("frame (best of 400 x 50): {:.3} us", best * 1e6);
    let best = realfft_best::<f64>(1024);
    println!("realfft f64 1024 (best): {:.3} us", best * 1e6);
    let best = realfft_best::<f32>(1024);
    println!("realfft f32 1024 (best): {:.3} us", best * 1e6);
    let k = ResampleKernel::new(32000, 16000, 6, 0.99).unwrap();
    let sig: Vec<f32> = (0..64000)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let best = best_of(100, 1, || {
        std::hint::black_box(resample_full(&k, &sig));
    });
    println!("resample 64000 -> 32000 (best): {:.1} us", best * 1e6);
    let data: Vec<i16> = (0..65792 * 4)
        .map(|i| ((i * 7919) % 20000) as i16 - 10000)
        .collect();
    let used = [0usize, 1, 2, 3];
    let mut out = Vec::new();
    let mut best = f64::INFINITY;
    for _ in 0..100 {
        out.clear();
        let t = Instant::now();
        ht_dsp::decode::downmix(Samples::I16(&data), 4, &used, Decoding::default(), &mut out)
            .unwrap();
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!("downmix 65792 x 4 (best): {:.1} us", best * 1e6);

    // End to end: the benchmark's window (65 792 x 4 int16 at 32 kHz), medians of 300.
    let cfg = e.cfg.clone();
    let k = ResampleKernel::new(32000, 16000, 6, 0.99).unwrap();
    let mut out = vec![0.0f32; 200 * 128];
    let med = |f: &mut dyn FnMut()| {
        for _ in 0..10 {
            f();
        }
        let mut ts: Vec<f64> = (0..300)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect();
        ts.sort_by(f64::total_cmp);
        ts[150] * 1e6
    };
    let full = med(&mut || {
        batch(
            &e,
            &k,
            Samples::I16(&data),
            4,
            None,
            Decoding::default(),
            &[65792],
            1,
            &mut out,
        )
        .unwrap()
    });
    println!("batch paper16k window (median of 300): {full:.1} us");
    let model: Vec<f32> = (0..32896 + 64)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let mut rs_out = vec![0.0f32; 32896];
    let mono: Vec<f32> = (0..65792 + 64)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let rs = med(&mut || k.compute_groups(&mono, -13, 0, 32896, &mut rs_out));
    println!("resample 32896 outputs (median): {rs:.1} us");
    let frames = med(&mut || {
        for (t, row) in out.chunks_exact_mut(128).enumerate() {
            e.frame(&mut w, &model[t * 160..t * 160 + 1024], row);
        }
    });
    println!("200 frames (median): {frames:.1} us");
    let fin = med(&mut || e.finalize(&mut out));
    println!("finalize 200 x 128 (median): {fin:.1} us");
    let _ = cfg;
    let mut power: Vec<f32> = (0..513)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
        .collect();
    power.resize(e.bank.power_len(), 0.0);
    let mut bands = vec![0.0f32; 128];
    let b = med(&mut || {
        for _ in 0..200 {
            unsafe { apply512(&e.bank, std::hint::black_box(&power), &mut bands) };
        }
    });
    println!(
        "200 bank.apply (median): {b:.1} us; {} weights",
        e.bank.weights.len()
    );
}

/// The best over `outer` timings of the mean time of one call of `f` in `inner` calls, in s.
fn best_of(outer: usize, inner: usize, mut f: impl FnMut()) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..outer {
        let t = Instant::now();
        for _ in 0..inner {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / inner as f64);
    }
    best
}

/// `best_of(400, 50, ..)` for realfft's forward transform of `n` points in `T`.
fn realfft_best<T: realfft::FftNum>(n: usize) -> f64 {
    let fft = realfft::RealFftPlanner::<T>::new().plan_fft_forward(n);
    let (mut a, mut b, mut s) = (
        fft.make_input_vec(),
        fft.make_output_vec(),
        fft.make_scratch_vec(),
    );
    best_of(400, 50, || {
        let _ = fft.process_with_scratch(&mut a, &mut b, &mut s);
    })
}

#[target_feature(enable = "avx512f")]
unsafe fn apply512(b: &ht_dsp::spectrum::SparseBank, p: &[f32], o: &mut [f32]) {
    b.apply(p, o)
}
