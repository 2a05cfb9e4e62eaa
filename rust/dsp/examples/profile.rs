//! Times the stages of the paper16k path (run: cargo run --release --example profile).
use ht_dsp::*;
use std::time::Instant;

fn main() {
    let cfg = SpecConfig {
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
    };
    let e = Engine::new(cfg).unwrap();
    let mut w = e.worker();
    let x: Vec<f32> = (0..1024)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let mut out = vec![0.0f32; 128];
    let mut best = f64::INFINITY;
    for _ in 0..400 {
        let t = Instant::now();
        for _ in 0..50 {
            e.frame(&mut w, &x, &mut out);
        }
        best = best.min(t.elapsed().as_secs_f64() / 50.0);
    }
    println!("frame (best of 400 x 50): {:.3} us", best * 1e6);
    {
        use realfft::RealFftPlanner;
        let fft = RealFftPlanner::<f64>::new().plan_fft_forward(1024);
        let (mut a, mut b, mut s) = (
            fft.make_input_vec(),
            fft.make_output_vec(),
            fft.make_scratch_vec(),
        );
        let mut best = f64::INFINITY;
        for _ in 0..400 {
            let t = Instant::now();
            for _ in 0..50 {
                let _ = fft.process_with_scratch(&mut a, &mut b, &mut s);
            }
            best = best.min(t.elapsed().as_secs_f64() / 50.0);
        }
        println!("realfft f64 1024 (best): {:.3} us", best * 1e6);
        let fft = RealFftPlanner::<f32>::new().plan_fft_forward(1024);
        let (mut a, mut b, mut s) = (
            fft.make_input_vec(),
            fft.make_output_vec(),
            fft.make_scratch_vec(),
        );
        let mut best = f64::INFINITY;
        for _ in 0..400 {
            let t = Instant::now();
            for _ in 0..50 {
                let _ = fft.process_with_scratch(&mut a, &mut b, &mut s);
            }
            best = best.min(t.elapsed().as_secs_f64() / 50.0);
        }
        println!("realfft f32 1024 (best): {:.3} us", best * 1e6);
    }
    let k = ResampleKernel::new(32000, 16000, 6, 0.99).unwrap();
    let sig: Vec<f32> = (0..64000)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let mut best = f64::INFINITY;
    for _ in 0..100 {
        let t = Instant::now();
        std::hint::black_box(resample_full(&k, &sig));
        best = best.min(t.elapsed().as_secs_f64());
    }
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

#[target_feature(enable = "avx512f")]
unsafe fn apply512(b: &ht_dsp::spectrum::SparseBank, p: &[f32], o: &mut [f32]) {
    b.apply(p, o)
}
