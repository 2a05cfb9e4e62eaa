"""(b) of ``python -m ht_service.bench serve``: a streaming tick with the frame-embedding cache
(one new audio block, the spectrogram window, the audio encoder and the head) vs an uncached full
forward from 4 JPEGs and raw audio, alternately, in one process."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bench.serve_common import ratios, summarize
from ht_service.bench.timing import time_interleaved

__all__ = ["bench_cached_tick", "print_tick"]


def bench_cached_tick(bundle: Path, episode: Path, threads: int, reps: int) -> dict[str, Any]:
    from ht_service.episodes import EpisodeReader
    from ht_service.imaging import decode_jpeg
    from ht_service.runtime import BundlePolicy, select_frame_indices
    from ht_service.server.session import Hello, StreamSession

    policy = BundlePolicy(bundle, threads=threads)
    r = EpisodeReader(episode)
    t_obs = float(r.frame_times_s[-1])
    end = r.sample_at_time(t_obs)
    idx = select_frame_indices(r.frame_times_s, t_obs, policy.frame_offsets, 30.0)
    jpegs = [r.jpeg(i) for i in idx]
    audio = np.ascontiguousarray(r.audio[:end])

    def uncached() -> None:
        policy.act([decode_jpeg(j) for j in jpegs], audio, 32000)

    hello = Hello(4, 32000, r.meta["audio_dtype"], 30.0, "request", 2, None, None)
    session = StreamSession(policy, hello, 4096 * 4096)
    first = r.first_sample_counter
    t_a = float(r.audio_capture_time_s[0])
    for row in range(0, end, 16000):
        session.push_audio(audio[row : row + 16000], first + row, t_a + row / 32000)
    for i in sorted(set(idx)):
        session.add_frame(r.jpeg(i), float(r.frame_times_s[i]))
    session.encode_pending()
    block = 32000 // 30
    t_next = [t_obs]

    def cached() -> None:
        # a new audio block arrives (one control step), then the tick: spectrogram window +
        # audio encoder + head; the 4 frame embeddings come from the cache
        row = int(np.random.default_rng(len(t_next)).integers(0, end - block))
        t_next[0] += block / 32000
        session.push_audio(
            np.ascontiguousarray(r.audio[row : row + block]), int(session.next_sample), t_next[0]
        )
        session.compute(t_obs)

    times = time_interleaved({"uncached": uncached, "cached": cached}, reps)
    t_unc, t_cac = times["uncached"], times["cached"]
    res = session.compute(t_obs)
    return {
        "threads": threads,
        "uncached_forward": summarize(t_unc),
        "cached_tick": summarize(t_cac),
        **ratios("ratio", t_unc, t_cac),
        "tick_frames_cached": res.timings["frames_cached"],
        "tick_breakdown_ms": {k: round(v, 3) for k, v in res.timings.items() if k.endswith("_ms")},
    }


def print_tick(b: dict[str, Any]) -> None:
    print(
        f"(b) uncached forward {b['uncached_forward']['median_ms']:.1f} "
        f"({b['uncached_forward']['min_ms']:.1f}) ms, cached tick "
        f"{b['cached_tick']['median_ms']:.1f} ({b['cached_tick']['min_ms']:.1f}) ms -> "
        f"{b['ratio_median']:.2f}x ({b['ratio_min']:.2f}x) cheaper"
    )
