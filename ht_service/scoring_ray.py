"""Offline batch scoring on Ray: ``ht score --ray`` (docs/serving.md, *Scale-out*).

The same scoring as :func:`ht_service.scoring.score_episodes`, spread over a Ray cluster:

- a Ray Dataset of the episode files (one row per file: its position, path and name);
- ``map_batches`` with a fixed-size actor pool (``ray.data.ActorPoolStrategy``): each actor
  loads the bundle once (one set of ONNX Runtime sessions, ``threads`` intra-op threads, that
  many CPUs reserved) and scores one whole episode per call with
  :func:`ht_service.scoring.score_episode`, the local scorer's own function, so the values are
  the same numbers;
- the driver collects the per-episode results as they finish, restores the input order and
  builds the same :class:`~ht_service.scoring.ScoreResult` (same JSON, same CSV).

An episode is the unit of work because scoring caches each frame's embedding within the
episode: splitting one across actors would encode frames twice. Paths must be readable at the
same place on every node that runs an actor (a shared file system), the bundle folder too.

Ray is imported only here, never on the serving path. Ray Data API:
https://docs.ray.io/en/latest/data/api/doc/ray.data.Dataset.map_batches.html
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.scoring import EpisodeScore, ProgressFn, ScoreResult

__all__ = ["score_episodes_ray"]

_ARRAYS = ("step_index", "step_time", "pred", "target", "chunk_mse_norm")


def _pack_score(score: EpisodeScore) -> bytes:
    """An EpisodeScore as msgpack (ht_service.wire: arrays exact, no pickle)."""
    from ht_service import wire

    out: dict[str, Any] = {k: v for k, v in score.to_dict().items()}
    for k in _ARRAYS:
        v = getattr(score, k)
        out[k] = None if v is None else np.ascontiguousarray(v)
    return wire.pack(out)


def _unpack_score(data: bytes) -> EpisodeScore:
    from ht_service import wire

    d = wire.unpack(bytes(data), max_bytes=1 << 31)
    return EpisodeScore(**d)


class _EpisodeScorer:
    """One Ray actor: the bundle loaded once, then one episode per call."""

    def __init__(self, bundle_dir: str, threads: int, stride: int, batch: int) -> None:
        from ht_service.runtime import BundlePolicy

        # verified once on the driver; the actor checks the hashes again (a node's copy of a
        # shared folder could differ) but does not warm up twice
        self.policy = BundlePolicy(bundle_dir, threads=threads, verify=True)
        self.stride, self.batch = stride, batch

    def __call__(self, rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from ht_service.scoring import score_episode

        packed = []
        for path, name in zip(rows["path"], rows["name"], strict=True):
            score = score_episode(
                self.policy, str(path), name=str(name), stride=self.stride, batch=self.batch
            )
            packed.append(_pack_score(score))
        return {"index": np.asarray(rows["index"]), "score": np.array(packed, dtype=object)}


def score_episodes_ray(
    bundle_dir: str | Path,
    paths: Sequence[str | Path],
    *,
    names: Sequence[str] | None = None,
    stride: int = 1,
    batch: int = 16,
    actors: int | None = None,
    threads: int = 1,
    address: str | None = None,
    progress: ProgressFn | None = None,
    init_kwargs: dict[str, Any] | None = None,
) -> ScoreResult:
    """Score episode files on Ray; the result equals ``score_episodes`` on the same files.

    ``address``: ``None`` joins the Ray instance this process already has, else starts a local
    one; ``"auto"`` joins the cluster this machine belongs to (``ray start``); ``"ray://..."``
    a remote cluster through Ray Client. ``actors``: the pool size (default: the cluster's CPUs
    // ``threads``). The Ray instance started here is shut down at the end.
    """
    try:
        import ray
    except ImportError as exc:
        raise ImportError(
            f"Ray is not installed ({exc}): pip install 'hearing-touch[ray]' (ray[data])"
        ) from exc

    from ht_service.bundle import verify_bundle

    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride!r}")
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads!r}")
    if actors is not None and actors < 1:
        raise ValueError(f"actors must be >= 1, got {actors!r}")
    bundle_dir = Path(bundle_dir).resolve()
    report = verify_bundle(bundle_dir, check_graphs=False)
    if not report.ok:
        raise ValueError(f"bundle {bundle_dir} failed verification: {'; '.join(report.problems)}")
    paths = [str(Path(p).resolve()) for p in paths]
    names = list(names) if names is not None else [Path(p).name for p in paths]
    if len(names) != len(paths):
        raise ValueError(f"{len(names)} names for {len(paths)} episode files")
    t0 = time.perf_counter()
    started_here = False
    if not ray.is_initialized():
        kwargs = {"include_dashboard": False, "log_to_driver": False}
        kwargs.update(init_kwargs or {})
        ray.init(address=address, **kwargs)
        started_here = True
    elif address is not None:
        raise ValueError("Ray is already initialised in this process: leave address unset")
    try:
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False
        if actors is None:
            cpus = float(ray.cluster_resources().get("CPU", 1.0))
            actors = max(1, int(cpus // threads))
        actors = min(actors, max(1, len(paths)))
        results: list[EpisodeScore | None] = [None] * len(paths)
        if paths:
            items = [
                {"index": i, "path": p, "name": n}
                for i, (p, n) in enumerate(zip(paths, names, strict=True))
            ]
            # one episode per block, so the pool hands episodes out one by one (made so at the
            # source: a repartition would need CPUs the actor pool may hold, and deadlock)
            ds = ray.data.from_items(items, override_num_blocks=len(items)).map_batches(
                _EpisodeScorer,
                fn_constructor_args=(str(bundle_dir), threads, stride, batch),
                batch_size=1,
                batch_format="numpy",
                compute=ray.data.ActorPoolStrategy(size=actors),
                num_cpus=threads,
            )
            steps = 0
            for done, row in enumerate(ds.iter_rows(), start=1):
                score = _unpack_score(row["score"])
                results[int(row["index"])] = score
                steps += score.steps
                if progress is not None:
                    progress(done, steps)
        missing = [names[i] for i, r in enumerate(results) if r is None]
        if missing:  # every row comes back or Ray raised; never report a partial result
            raise RuntimeError(f"Ray returned no result for {missing}")
        from ht_service.bundle import bundle_id

        return ScoreResult(
            bundle_id=bundle_id(bundle_dir),
            stride=stride,
            episodes=[r for r in results if r is not None],
            seconds=time.perf_counter() - t0,
        )
    finally:
        if started_here:
            ray.shutdown()
