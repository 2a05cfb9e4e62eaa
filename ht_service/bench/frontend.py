"""Frontend benchmark (one process, one thread, the same config and inputs):

(a) a full window (paper16k: 200 frames, 2.06 s) from 4-channel 32 kHz int16 capture:
    ours (`spectrogram`) vs torchaudio (mean + functional.resample + MelSpectrogram +
    AmplitudeToDB) vs librosa (mean + resample + melspectrogram + power_to_db);
(b) one 33 ms streaming tick (push 1067 samples, read the window) vs our full recompute.

Prints median times and ratios; `--json` prints one JSON object. Goals: >= 5x torchaudio and
>= 20x librosa on (a); a tick >= 10x cheaper than a full recompute.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

CAPTURE_RATE = 32000
CHANNELS = 4
TICK = 1067


def _median_ms(fn: Callable[[], Any], repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def run(repeats: int = 200, preset: str = "paper16k", references: bool = True) -> dict[str, Any]:
    """Runs the benchmark and returns the figures (milliseconds, ratios)."""
    from ht_service import frontend as fe

    cfg = fe.FrontendConfig.preset(preset)
    ratio = CAPTURE_RATE / cfg.model_rate_hz
    span = cfg.span_samples  # model-rate samples of one window
    n_capture = int(span * ratio) + 64
    rng = np.random.default_rng(0)
    x = (rng.standard_normal((n_capture, CHANNELS)) * 3000).astype(np.int16)

    result: dict[str, Any] = {
        "preset": preset,
        "input": f"{n_capture} x {CHANNELS} int16 at {CAPTURE_RATE} Hz",
        "window_shape": list(cfg.shape),
        "repeats": repeats,
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
    }
    ours = _median_ms(lambda: fe.spectrogram(x, CAPTURE_RATE, cfg), repeats)
    result["ours_full_ms"] = ours

    if references and cfg.filterbank == "mel" and cfg.compression == "db" and not cfg.center:
        try:
            import torch
            import torchaudio
        except ImportError:
            torch = None
        if torch is not None:
            torch.set_num_threads(1)
            mel = torchaudio.transforms.MelSpectrogram(
                cfg.model_rate_hz,
                n_fft=cfg.n_fft,
                win_length=cfg.win_length,
                hop_length=cfg.hop_length,
                f_min=cfg.f_min,
                f_max=cfg.f_max,
                n_mels=cfg.n_mels,
                center=False,
                mel_scale=cfg.mel_scale,
                norm=cfg.mel_norm,
            )
            to_db = torchaudio.transforms.AmplitudeToDB("power", top_db=cfg.top_db)

            def torch_path() -> Any:
                with torch.inference_mode():
                    w = torch.from_numpy(x).to(torch.float32).div_(32768.0).mean(dim=1)
                    y = torchaudio.functional.resample(w, CAPTURE_RATE, cfg.model_rate_hz)
                    return to_db(mel(y[-span:]))

            ms = _median_ms(torch_path, max(20, repeats // 2))
            result["torchaudio_full_ms"] = ms
            result["speedup_vs_torchaudio"] = ms / ours
        try:
            import librosa
        except ImportError:
            librosa = None
        if librosa is not None:

            def librosa_path() -> Any:
                w = (x.astype(np.float32) / 32768.0).mean(axis=1)
                y = librosa.resample(w, orig_sr=CAPTURE_RATE, target_sr=cfg.model_rate_hz)
                s = librosa.feature.melspectrogram(
                    y=y[-span:],
                    sr=cfg.model_rate_hz,
                    n_fft=cfg.n_fft,
                    hop_length=cfg.hop_length,
                    win_length=cfg.win_length,
                    center=False,
                    n_mels=cfg.n_mels,
                    fmin=cfg.f_min,
                    fmax=cfg.f_max,
                    htk=cfg.mel_scale == "htk",
                    norm=cfg.mel_norm,
                )
                return librosa.power_to_db(s, ref=cfg.ref, amin=cfg.amin, top_db=cfg.top_db)

            ms = _median_ms(librosa_path, max(10, repeats // 4))
            result["librosa_full_ms"] = ms
            result["speedup_vs_librosa"] = ms / ours

    # (b) streaming tick: 1067 new samples, then the window.
    stream = fe.StreamingFrontend(cfg, CHANNELS, CAPTURE_RATE, dtype="int16")
    long = (rng.standard_normal((CAPTURE_RATE * 4, CHANNELS)) * 3000).astype(np.int16)
    stream.push(long[: CAPTURE_RATE * 3])
    pos = [CAPTURE_RATE * 3]

    def tick() -> Any:
        p = pos[0]
        if p + TICK > len(long):
            p = 0
        stream.push(long[p : p + TICK])
        pos[0] = p + TICK
        return stream.window()

    tick_ms = _median_ms(tick, repeats * 2)
    result["stream_tick_ms"] = tick_ms
    result["full_recompute_ms"] = ours
    result["tick_cheaper_than_recompute"] = ours / tick_ms
    goals = {"tick_cheaper_than_recompute": 10.0}
    if "speedup_vs_torchaudio" in result:
        goals["speedup_vs_torchaudio"] = 5.0
    if "speedup_vs_librosa" in result:
        goals["speedup_vs_librosa"] = 20.0
    result["goals"] = goals
    result["goals_met"] = {k: bool(result[k] >= v) for k, v in goals.items()}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ht_service.bench frontend",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeats", type=int, default=200, help="timed runs of our path")
    parser.add_argument("--preset", default="paper16k", help="frontend preset")
    parser.add_argument("--no-references", action="store_true", help="skip torchaudio and librosa")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats}: must be >= 1")
    r = run(args.repeats, args.preset, not args.no_references)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"frontend benchmark, preset {r['preset']}, input {r['input']}, one thread")
    print(f"(a) full window {tuple(r['window_shape'])}: medians")
    print(f"    ours        {r['ours_full_ms']:8.3f} ms")
    for name, key, sk in (
        ("torchaudio", "torchaudio_full_ms", "speedup_vs_torchaudio"),
        ("librosa", "librosa_full_ms", "speedup_vs_librosa"),
    ):
        if key in r:
            print(
                f"    {name:<11} {r[key]:8.3f} ms   ours is {r[sk]:6.1f}x faster "
                f"(goal {r['goals'][sk]:.0f}x)"
            )
    print(
        f"(b) streaming tick ({TICK} samples + window) {r['stream_tick_ms']:8.4f} ms; "
        f"full recompute {r['full_recompute_ms']:.3f} ms -> "
        f"{r['tick_cheaper_than_recompute']:.1f}x cheaper (goal 10x)"
    )
    met = ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in r["goals_met"].items())
    print(f"goals met: {met}")
    return 0
