"""Cross-session batching: several sessions' chunks, or frame encodes, share encoder calls.

The model work of a chunk runs in phases (``StreamSession.plan_chunk``, then the encoders and the
head here, then ``StreamSession.finish_chunk``), so :func:`compute_chunks` can run the chunks of
several sessions as one audio-encoder call, one vision-encoder call for the frames they still
need and one fusion-head call; :func:`encode_frames` encodes several sessions' new frames in one
vision-encoder call. One session's chunk alone goes through the same code (a batch of one), so
batching changes which rows share a call, never what a row computes: the graphs have a dynamic
batch dimension (ht_service/export.py) and every row is computed on its own (eval-mode
normalisation, no cross-row operator), equal to the unbatched result within float rounding. A
graph quantised *dynamically* (``ht_service.quantize``: activation ranges computed per call, the
int8 fusion head by default) is the exception, as a row's range would then depend on the other
rows of its call: such a graph runs one row per call (:func:`rows_per_call`).

The pool (``InferencePool.run_batched``) forms the batches: a job takes every item of its kind
waiting, at most ``HT_BATCH_MAX``, and waits up to ``HT_BATCH_WAIT_MS`` for more only while the
pool has nothing else queued and more sessions are open than the batch holds. Under load the
queue fills while a batch runs, so the next one is larger with no wait at all. Chunks keep their
priority over frame encodes (two queues in the pool, as without batching) and a session's newer
request still supersedes its waiting one (ht_service/server/stream.py: a session has at most one
item in a chunk batch). Written here rather than taken from a serving library: the batches hold
sessions' streaming state (frame caches, audio windows), not independent tensors, and must obey
the chunk rules above; Triton or Ray Serve batching would need the whole session moved there.
"""

from __future__ import annotations

import time
import weakref
from collections.abc import Callable, Sequence
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from ht_service.server.inputs import InputError
from ht_service.server.pool import BatchSpec

if TYPE_CHECKING:
    from ht_service.server.session import ChunkPlan, FrameEntry, StreamSession, TickResult

__all__ = ["Batching", "compute_chunks", "encode_frames", "for_state"]


def rows_per_call(policy: Any, role: str, max_rows: int | None) -> int | None:
    """How many rows one call of graph ``role`` may hold: ``max_rows`` (None: all), or 1 for a
    dynamically quantised graph, whose per-call activation ranges couple the rows of a call."""
    graphs = (policy.manifest.get("precision") or {}).get("graphs") or {}
    return 1 if (graphs.get(role) or {}).get("scheme") == "dynamic" else max_rows


def _run_rows(
    fn: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    owners: Sequence[int],
    max_rows: int | None,
    encoder: str,
    metrics: Any,
    sessions: Sequence[StreamSession],
) -> np.ndarray:
    """``fn`` over the rows of ``x`` in calls of at most ``max_rows``; ``owners[i]`` is the index
    in ``sessions`` of row i's session (for the per-session and batched-call counters)."""
    step = max(1, int(max_rows)) if max_rows else len(x)
    outs = []
    for lo in range(0, len(x), step):
        outs.append(fn(x[lo : lo + step]))
        hi = min(lo + step, len(x))
        who = {id(sessions[owners[i]]): sessions[owners[i]] for i in range(lo, hi)}
        shared = len(who) > 1
        for s in who.values():
            with s._lock:
                if encoder == "vision":
                    s.vision_calls += 1
                    s.vision_shared_calls += int(shared)
                    s.vision_call_rows += hi - lo
                else:
                    s.audio_calls += 1
                    s.audio_shared_calls += int(shared)
                    s.audio_call_rows += hi - lo
        if metrics is not None:
            metrics.encoder_calls_total.labels(encoder=encoder).inc()
            metrics.encoder_rows_total.labels(encoder=encoder).inc(min(step, len(x) - lo))
            if shared:
                metrics.encoder_batched_calls_total.labels(encoder=encoder).inc()
    return np.concatenate(outs) if len(outs) > 1 else outs[0]


def encode_frames(
    groups: Sequence[tuple[StreamSession, list[FrameEntry]]],
    *,
    metrics: Any = None,
    max_rows: int | None = None,
    in_chunk: bool = False,
) -> list[int]:
    """Decode, preprocess and encode claimed frames of one or more sessions (the same policy)
    in as few vision-encoder calls as ``max_rows`` allows; returns how many each group
    encoded. A frame that does not decode gets its error; an encoder failure marks every frame
    and raises."""
    sessions = [s for s, _ in groups]
    try:
        return _encode_frames(groups, sessions, metrics, max_rows, in_chunk)
    finally:
        # whatever failed, no claimed frame is left for a chunk to wait on forever
        for _, entries in groups:
            for f in entries:
                if not f.done.is_set():
                    f.error = f.error or "the frame's encoder job failed"
                    f.raw = None
                    f.done.set()


def _encode_frames(
    groups: Sequence[tuple[StreamSession, list[FrameEntry]]],
    sessions: list[StreamSession],
    metrics: Any,
    max_rows: int | None,
    in_chunk: bool,
) -> list[int]:
    rows: list[tuple[int, FrameEntry]] = []
    images = []
    for gi, (session, entries) in enumerate(groups):
        ok, imgs = session.prepare_images(entries)
        rows.extend((gi, f) for f in ok)
        images.extend(imgs)
    counts = [0] * len(groups)
    if not rows:
        return counts
    policy = sessions[0].policy
    if any(s.policy is not policy for s in sessions):
        raise ValueError("frames of sessions with different policies cannot share a batch")
    try:
        embs = _run_rows(
            policy.embed_frames,
            np.stack(images),
            [gi for gi, _ in rows],
            rows_per_call(policy, "vision", max_rows),
            "vision",
            metrics,
            sessions,
        )
    except Exception as exc:
        for _, f in rows:
            f.error = f"vision encoder failed: {exc}"
            f.raw = None
            f.done.set()
        raise
    for (gi, f), e in zip(rows, embs, strict=True):
        f.emb = e
        f.raw = None
        f.done.set()
        counts[gi] += 1
    for gi, s in enumerate(sessions):
        with s._lock:
            s.frames_encoded += counts[gi]
            if in_chunk:
                s.frames_encoded_in_chunks += counts[gi]
    if metrics is not None:
        metrics.frames_encoded_total.inc(len(rows))
    return counts


def compute_chunks(
    plans: Sequence[ChunkPlan],
    *,
    metrics: Any = None,
    max_rows: int | None = None,
    deliver: Callable[[int, Any], None] | None = None,
) -> list[TickResult | BaseException]:
    """The encoders and the head for planned chunks of one or more sessions (one plan per
    session): one result per plan, a :class:`TickResult` or the error that chunk alone met (a
    frame that did not decode). An encoder failure raises (every chunk of the batch fails).

    Chunks whose frames are all cached get their head (together) before the others' frames are
    encoded, and ``deliver(i, result)`` hands them over at once: one robot's uncached frames do
    not delay another robot's chunk."""

    results: list[Any] = [None] * len(plans)
    if not plans:
        return results
    sessions = [p.session for p in plans]
    policy = sessions[0].policy
    if any(s.policy is not policy for s in sessions):
        raise ValueError("chunks of sessions with different policies cannot share a batch")
    t0 = time.perf_counter()
    heard = [i for i, p in enumerate(plans) if p.spec is not None]
    if heard:
        embs = _run_rows(
            policy.embed_audio,
            np.concatenate([plans[i].spec for i in heard]),  # type: ignore[misc]
            heard,
            rows_per_call(policy, "audio", max_rows),
            "audio",
            metrics,
            sessions,
        )
        for j, i in enumerate(heard):
            plans[i].audio_emb = embs[j : j + 1]
    t1 = time.perf_counter()
    # claimed only now: a background encode on another worker may take a new frame meanwhile
    for p in plans:
        p.mine = p.session._claim(p.unique)
    t2 = time.perf_counter()
    ready = [i for i, p in enumerate(plans) if all(f.emb is not None for f in p.unique)]
    rest = [i for i in range(len(plans)) if i not in set(ready)]
    for group in (ready, rest):
        if not group:
            continue
        todo = [(plans[i].session, plans[i].mine) for i in group if plans[i].mine]
        if todo:
            encode_frames(todo, metrics=metrics, max_rows=max_rows, in_chunk=True)
        for i in group:
            for f in plans[i].unique:
                f.done.wait()
        t3 = time.perf_counter()
        ok = []
        for i in group:
            bad = [f for f in plans[i].chosen if f.emb is None]
            if bad:
                results[i] = InputError("jpeg", bad[0].error or "frame could not be encoded")
            else:
                ok.append(i)
        actions = _head(policy, [plans[i] for i in ok], max_rows)
        t4 = time.perf_counter()
        ms = {"audio_ms": (t1 - t0) * 1e3, "vision_ms": (t3 - t2) * 1e3, "head_ms": (t4 - t3) * 1e3}
        for j, i in enumerate(ok):
            results[i] = plans[i].session.finish_chunk(plans[i], actions[j], ms)
        if deliver is not None and group is ready and rest:
            for i in group:
                deliver(i, results[i])
        t2 = time.perf_counter()  # the second group's vision time starts here
    return results


def _head(policy: Any, plans: Sequence[ChunkPlan], max_rows: int | None) -> Any:
    """The fusion head for planned chunks whose frame embeddings are all there, batched."""
    if not plans:
        return []
    frame_emb = np.stack([np.stack([f.emb for f in p.chosen]) for p in plans])
    audio_emb = None
    if policy.uses_audio:
        audio_emb = np.concatenate([p.audio_emb for p in plans])  # type: ignore[misc]
    per_call = rows_per_call(policy, "fusion", max_rows)
    step = max(1, int(per_call)) if per_call else len(plans)
    return np.concatenate(
        [
            policy.head(
                frame_emb[lo : lo + step], None if audio_emb is None else audio_emb[lo : lo + step]
            )
            for lo in range(0, len(plans), step)
        ]
    )


def _chunk_batch(
    metrics: Any,
    max_rows: int,
    items: list[tuple[StreamSession, float]],
    deliver: Callable[[int, Any], None] | None = None,
) -> list:
    """A pool batch of ``(session, observation_time)``: plan each, then compute them together."""
    out: list[Any] = [None] * len(items)
    plans, where = [], []
    for i, (session, t) in enumerate(items):
        try:
            plans.append(session.plan_chunk(t))
            where.append(i)
        except Exception as exc:  # one session's bad state fails its own chunk only
            out[i] = exc
    early = None if deliver is None else (lambda j, r: deliver(where[j], r))
    done = compute_chunks(plans, metrics=metrics, max_rows=max_rows, deliver=early)
    for i, r in zip(where, done, strict=True):
        out[i] = r
    return out


def _frames_batch(
    metrics: Any,
    max_rows: int,
    items: list[tuple[StreamSession, int]],
    deliver: Callable[[int, Any], None] | None = None,
) -> list:
    """A pool batch of ``(session, limit)``: each session's newest needed frames, one call."""
    groups = [(s, s.take_pending(limit)) for s, limit in items]
    return encode_frames(groups, metrics=metrics, max_rows=max_rows)


class Batching:
    """The two batch kinds of one server (``HT_BATCH``, ``HT_BATCH_MAX``, ``HT_BATCH_WAIT_MS``)."""

    def __init__(self, settings: Any, metrics: Any, contributors: Callable[[], int]) -> None:
        self.enabled = bool(settings.batch)
        self.max_rows = int(settings.batch_max)
        wait_s = float(settings.batch_wait_ms) / 1e3
        self.chunks = BatchSpec(
            "chunk", partial(_chunk_batch, metrics, self.max_rows), self.max_rows, wait_s,
            contributors,
        )  # fmt: skip
        self.frames = BatchSpec(
            "frames", partial(_frames_batch, metrics, self.max_rows), self.max_rows, wait_s,
            contributors,
        )  # fmt: skip


_by_state: weakref.WeakKeyDictionary[Any, Batching] = weakref.WeakKeyDictionary()


def for_state(state: Any) -> Batching:
    """The server's :class:`Batching` (made on first use from its settings and metrics)."""
    b = _by_state.get(state)
    if b is None:
        b = _by_state[state] = Batching(state.settings, state.metrics, lambda: state.sessions)
    return b
