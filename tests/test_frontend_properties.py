"""Property tests: any block sizes and any gaps give exactly the batch result on the
zero-filled signal (the streaming definition is the batch definition)."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ht_service import frontend as fe
from ht_service.frontend import FrontendConfig, StreamingFrontend

BASE = (np.random.default_rng(99).standard_normal((60000, 2)) * 3000).astype(np.int16)

blocks = st.lists(
    st.tuples(
        st.integers(min_value=1, max_value=4000),  # block size
        st.one_of(  # gap before the block (an overflow), usually none
            st.just(0),
            st.just(0),
            st.integers(min_value=1, max_value=3000),
            st.integers(min_value=50_000, max_value=400_000),
        ),
        st.booleans(),  # read the window after this block?
    ),
    min_size=1,
    max_size=25,
)


def _run(cfg: FrontendConfig, rate: int, plan: list[tuple[int, int, bool]]) -> None:
    stream = StreamingFrontend(cfg, channels=2, rate=rate, dtype="int16")
    filled: list[np.ndarray] = []
    pos, idx = 0, 0
    checks: list[tuple[int, fe.AudioWindow]] = []
    for size, gap, read in plan:
        if pos >= len(BASE):
            break
        blk = BASE[pos : pos + size]
        idx += gap
        if gap and filled:  # the first block's index is the stream's origin, not a gap
            filled.append(np.zeros((gap, 2), np.int16))
        stream.push(blk, first_sample_index=idx)
        filled.append(blk)
        pos += len(blk)
        idx += len(blk)
        if read:
            checks.append((idx, stream.window()))
    checks.append((idx, stream.window()))
    signal = np.concatenate(filled)
    origin = plan[0][1]
    ends = [end - origin for end, _ in checks]
    batch = fe.spectrogram_batch(signal, rate, cfg, ends)
    span = cfg.span_samples * rate / cfg.model_rate_hz
    for (end, win), ref in zip(checks, batch, strict=True):
        assert win.end_sample == end
        assert np.abs(win.spectrogram - ref).max() <= 1e-5
        assert 0.0 <= win.real_fraction <= 1.0
        assert win.gap_samples <= span + 1


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=blocks)
def test_paper16k_any_blocks_and_gaps_equal_batch(plan: list[tuple[int, int, bool]]) -> None:
    _run(FrontendConfig.preset("paper16k"), 32000, plan)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=blocks, rate=st.sampled_from([32000, 48000]))
def test_avid24k_any_blocks_and_gaps_equal_batch(
    plan: list[tuple[int, int, bool]], rate: int
) -> None:
    _run(FrontendConfig.preset("avid24k"), rate, plan)
