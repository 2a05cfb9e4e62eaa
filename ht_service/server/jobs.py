"""Offline batch scoring jobs over HTTP (``/v1/score``; docs/protocol.md §4).

Jobs run one at a time in their own worker thread (not the live inference pool, so a long job
never queues ahead of a robot's chunk). Episode names are resolved under ``HT_DATA_ROOT`` and
must stay inside it; uploads go to a per-job temporary folder that is removed afterwards.
"""

from __future__ import annotations

import asyncio
import logging
import shutil
import tempfile
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from pydantic_core import PydanticCustomError
from starlette.datastructures import UploadFile
from starlette.requests import ClientDisconnect

from client import contract
from client.contract import (
    MAX_EPISODES_PER_JOB,
    MAX_SCORE_FORM_FIELD_BYTES,
    MAX_SCORE_JSON_BYTES,
)
from ht_service import wire
from ht_service.server.act import limited_request, read_body
from ht_service.server.deps import Authorized, State
from ht_service.server.errors import ERROR_RESPONSES, ApiError, clean_message
from ht_service.server.inputs import shown

log = logging.getLogger("ht_service.server")

__all__ = ["Job", "JobManager", "resolve_under_root", "router"]

MAX_JSON_BODY = MAX_SCORE_JSON_BYTES
MAX_FORM_FIELD = MAX_SCORE_FORM_FIELD_BYTES


def resolve_under_root(root: Path, name: Any) -> Path:
    """``root / name`` if it is a file inside ``root`` (symlinks resolved), else ApiError 400/404.

    Absolute names, ``..`` components and links pointing outside are refused.
    """
    if not isinstance(name, str) or not name or len(name) > 1024 or "\x00" in name:
        raise ApiError(
            400, "bad_path", f"episode name {shown(name)} must be a non-empty string (<= 1024)"
        )
    p = Path(name)
    if p.is_absolute() or name.startswith(("/", "\\")) or ".." in p.parts or "\\" in name:
        raise ApiError(
            400,
            "bad_path",
            f"episode name {shown(name)} must be relative to the data root, no '..'",
        )
    root_r = root.resolve()
    full = (root_r / p).resolve()
    if not full.is_relative_to(root_r):
        raise ApiError(
            400, "bad_path", f"episode name {shown(name)} resolves outside the data root"
        )
    if not full.is_file():
        raise ApiError(
            404, "not_found", f"episode {shown(name)} does not exist under the data root"
        )
    return full


@dataclass
class Job:
    id: str
    names: list[str]
    paths: list[Path]
    stride: int
    tmpdir: Path | None = None
    status: str = "queued"
    error: str | None = None
    created: float = field(default_factory=time.time)
    finished: float | None = None
    episodes_done: int = 0
    steps_done: int = 0
    steps_total: int = 0
    result: Any = None  # ScoreResult
    result_dict: dict[str, Any] | None = None
    cancel: threading.Event = field(default_factory=threading.Event)

    def status_dict(self) -> dict[str, Any]:
        total = self.steps_total
        return {
            "job_id": self.id,
            "status": self.status,
            "progress": {
                "episodes_done": self.episodes_done,
                "episodes_total": len(self.paths),
                "steps_done": self.steps_done,
                "steps_total": total,
                "fraction": (self.steps_done / total) if total else (1.0 if self.finished else 0.0),
            },
            "error": self.error,
            "summary": None if self.result_dict is None else self.result_dict["summary"],
            "created": self.created,
            "finished": self.finished,
        }


class JobManager:
    def __init__(self, state: Any) -> None:
        self.state = state
        self.jobs: OrderedDict[str, Job] = OrderedDict()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ht-score")
        self._lock = threading.Lock()

    def submit(self, job: Job) -> None:
        with self._lock:
            active = sum(1 for j in self.jobs.values() if j.finished is None)
            if active >= self.state.settings.max_jobs:
                if job.tmpdir is not None:
                    shutil.rmtree(job.tmpdir, ignore_errors=True)
                raise ApiError(
                    429, "busy", f"{active} scoring jobs are queued or running; try again later"
                )
            self.jobs[job.id] = job
            finished = [j for j in self.jobs.values() if j.finished is not None]
            while len(finished) > self.state.settings.max_jobs:
                old = finished.pop(0)
                self.jobs.pop(old.id, None)
        self._executor.submit(self._run, job)

    def get(self, job_id: str) -> Job:
        job = self.jobs.get(job_id)
        if job is None:
            raise ApiError(404, "not_found", f"no scoring job {shown(job_id)}")
        return job

    def _run(self, job: Job) -> None:
        from ht_service.scoring import ScoreCancelled, count_steps, score_episodes

        try:
            if job.cancel.is_set():
                job.status = "cancelled"
                return
            job.status = "running"
            policy = self.state.policy
            if policy is None:
                raise RuntimeError(f"server not ready: {self.state.not_ready_reason}")
            job.steps_total = sum(count_steps(p, job.stride) for p in job.paths)

            def progress(episodes: int, steps: int) -> None:
                job.episodes_done = episodes
                job.steps_done = steps

            res = score_episodes(
                policy,
                job.paths,
                names=job.names,
                stride=job.stride,
                batch=self.state.settings.score_batch,
                progress=progress,
                cancelled=job.cancel.is_set,
                image_limits=self.state.settings.image_limits,
            )
            job.result = res
            job.result_dict = res.to_dict(np.asarray(policy.action_std, dtype=np.float64))
            job.status = "done"
        except ScoreCancelled:
            job.status = "cancelled"
        except Exception as exc:
            log.exception("scoring job %s failed", job.id)
            job.status = "failed"
            job.error = clean_message(f"{type(exc).__name__}: {exc}")
        finally:
            job.finished = time.time()
            if job.tmpdir is not None:
                shutil.rmtree(job.tmpdir, ignore_errors=True)

    def shutdown(self) -> None:
        for job in list(self.jobs.values()):
            job.cancel.set()
        self._executor.shutdown(wait=False, cancel_futures=True)


def _stride(v: Any) -> int:
    try:
        return contract.parse_stride(v)
    except PydanticCustomError as exc:
        status, code = (422, "invalid_value") if exc.type == "invalid_value" else (400, "bad_field")
        raise ApiError(status, code, f"stride {exc.message()}", "stride") from None


def _score_request(req: dict[str, Any]) -> contract.ScoreRequest:
    try:
        return contract.ScoreRequest.model_validate(req)
    except ValidationError as exc:
        p = contract.problem(exc, contract.ScoreRequest)
        if p.field == "stride":
            status, code = (422, "invalid_value") if p.invalid else (400, "bad_field")
            raise ApiError(status, code, f"stride {p.message}", "stride") from None
        raise ApiError(400, "bad_field", f"{p.field} {p.message}", p.field) from None


SCORE_OPENAPI: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": contract.ScoreRequest.model_json_schema()},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "episodes": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "episode files (HDF5), one part each",
                        },
                        "stride": {"type": "string", "description": "score every n-th step"},
                    },
                    "required": ["episodes"],
                }
            },
        },
    }
}

router = APIRouter(tags=["score"], dependencies=Authorized)


@router.post(
    "/v1/score",
    status_code=202,
    response_model=contract.ScoreJob,
    openapi_extra=SCORE_OPENAPI,
    responses=ERROR_RESPONSES,
)
async def create_job(request: Request, state: State) -> JSONResponse:
    """Queue a scoring job: episode names under HT_DATA_ROOT (JSON) or uploaded files."""
    settings = state.settings
    if state.policy is None or not state.ready:
        raise ApiError(503, "not_ready", f"server not ready: {state.not_ready_reason}")
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    job_id = uuid.uuid4().hex[:16]
    if media == "application/json":
        body = await read_body(request, MAX_JSON_BODY)
        try:
            req = wire.loads_json(body)
        except wire.WireError as exc:
            raise ApiError(400, "bad_json", f"body: {exc}") from None
        if not isinstance(req, dict):
            raise ApiError(400, "bad_json", "body must be a JSON object")
        if settings.data_root is None:
            raise ApiError(
                400,
                "no_data_root",
                "this server has no HT_DATA_ROOT; upload the episode files instead",
            )
        score = _score_request(req)
        names = score.episodes
        paths = [resolve_under_root(settings.data_root, n) for n in names]
        job = Job(job_id, [str(n) for n in names], paths, score.stride)
    elif media == "multipart/form-data":
        tmp = Path(tempfile.mkdtemp(prefix=f"ht-score-{job_id}-"))
        try:
            form = await limited_request(request, settings.max_upload_bytes).form(
                max_files=MAX_EPISODES_PER_JOB, max_fields=8, max_part_size=MAX_FORM_FIELD
            )
            names, paths = [], []
            for i, part in enumerate(form.getlist("episodes")):
                if not isinstance(part, UploadFile):
                    raise ApiError(400, "bad_field", "episodes parts must be files", "episodes")
                base = Path(part.filename or f"episode_{i}.h5").name or f"episode_{i}.h5"
                dest = tmp / f"{i:05d}_{base}"
                with open(dest, "wb") as out:
                    await asyncio.to_thread(shutil.copyfileobj, part.file, out, 1 << 20)
                names.append(base)
                paths.append(dest)
            if not paths:
                raise ApiError(400, "bad_field", "no 'episodes' file parts", "episodes")
            stride = form.get("stride")
            job = Job(
                job_id,
                names,
                paths,
                _stride(stride if isinstance(stride, str) else None),
                tmpdir=tmp,
            )
        except (ApiError, ClientDisconnect):
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        except Exception as exc:  # MultiPartException and friends
            shutil.rmtree(tmp, ignore_errors=True)
            detail = getattr(exc, "message", None) or getattr(exc, "detail", None) or str(exc)
            raise ApiError(400, "bad_message", f"unreadable multipart body: {detail}") from None
    else:
        raise ApiError(
            415,
            "unsupported_media_type",
            f"Content-Type {media or '(none)'!r}: send application/json (names under the "
            "data root) or multipart/form-data (uploads)",
        )
    state.jobs.submit(job)
    # the status at this moment: usually "queued", but the job may have started already
    return JSONResponse(
        {"job_id": job.id, "status": job.status, "episodes": len(job.paths)}, status_code=202
    )


@router.get("/v1/score/{job_id}", response_model=contract.ScoreStatus, responses=ERROR_RESPONSES)
async def job_status(job_id: str, state: State) -> dict[str, Any]:
    """A job's status and progress."""
    return state.jobs.get(job_id).status_dict()


@router.get(
    "/v1/score/{job_id}/result",
    response_model=contract.ScoreResult,
    responses={
        200: {"content": {"text/csv": {"schema": {"type": "string"}}}},
        409: {"model": contract.ErrorBody, "description": "not_done"},
        **ERROR_RESPONSES,
    },
)
async def job_result(
    job_id: str, state: State, format: str = "json", table: str = "steps"
) -> Response:
    """A finished job's result: JSON, or CSV (``format=csv``) of the steps or episodes."""
    job = state.jobs.get(job_id)
    if job.status != "done" or job.result is None:
        raise ApiError(409, "not_done", f"job {job_id} is {job.status}, not done")
    if format == "json":
        return JSONResponse(job.result_dict)
    if format != "csv":
        raise ApiError(422, "invalid_value", f"format must be json or csv, got {shown(format)}")
    if table == "steps":
        text = job.result.steps_csv(np.asarray(state.policy.action_std, dtype=np.float64))
    elif table == "episodes":
        text = job.result.episodes_csv()
    else:
        raise ApiError(422, "invalid_value", f"table must be steps or episodes, got {shown(table)}")
    return Response(text, media_type="text/csv")


@router.delete("/v1/score/{job_id}", response_model=contract.ScoreStatus, responses=ERROR_RESPONSES)
async def cancel_job(job_id: str, state: State) -> dict[str, Any]:
    """Cancel a queued or running job."""
    job = state.jobs.get(job_id)
    job.cancel.set()
    if job.status == "queued":
        job.status = "cancelled"
    return job.status_dict()
