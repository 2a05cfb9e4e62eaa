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
    let k = ResampleKernel::new(32000, 16000, 6, 0.99).unwrap();
    let sig: Vec<f32> = (0..64000)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let t = Instant::now();
    for _ in 0..200 {
        std::hint::black_box(resample_full(&k, &sig));
    }
    println!(
        "resample 64000: {:.1} us",
        t.elapsed().as_secs_f64() / 200.0 * 1e6
    );
}
