"""The server the FastAPI way: routers with request and response models from the contract, the
OpenAPI document and its /docs page behind the token, metrics labels from the routes, and the
typed settings."""

from __future__ import annotations

import re
from pathlib import Path

import httpx
from live_service import Uvicorn, free_port
from server_helpers import serve_in_thread, wait_ready

from client import contract
from ht_service.server.app import create_app
from ht_service.server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "openapi-test-token-789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _schema_routes(routes) -> set[tuple[str, str]]:
    """(method, path) of every route meant for the document, through included routers."""
    from fastapi.routing import APIRoute

    out: set[tuple[str, str]] = set()
    for r in routes:
        inner = getattr(r, "original_router", None)  # an included router (FastAPI >= 0.16x)
        if inner is not None:
            out |= _schema_routes(inner.routes) if r.include_context.include_in_schema else set()
        elif isinstance(r, APIRoute) and r.include_in_schema:
            out |= {(m.lower(), r.path) for m in r.methods}
    return out


def test_openapi_and_docs_are_behind_the_token_and_describe_every_route() -> None:
    server = Uvicorn(None, free_port(), token=TOKEN).start()
    try:
        url = server.url
        assert httpx.get(url + "/healthz").status_code == 200  # liveness needs no token
        for path in ("/openapi.json", "/docs"):
            r = httpx.get(url + path)
            assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized", path
        doc = httpx.get(url + "/openapi.json", headers=AUTH).json()
        page = httpx.get(url + "/docs", headers=AUTH)
        assert page.status_code == 200 and "swagger-ui" in page.text
        assert "/openapi.json" in page.text
        # the live page's login cookie opens them too (a browser cannot send the header)
        login = httpx.post(url + "/ui/login", data={"token": TOKEN})
        assert login.status_code == 303
        cookies = dict(login.cookies)
        assert httpx.get(url + "/openapi.json", cookies=cookies).status_code == 200
        assert httpx.get(url + "/openapi.json", cookies={"ht_ui_token": "wrong"}).status_code == 401
    finally:
        server.stop()

    app = create_app(Settings())
    documented = {(m, p) for p, ops in doc["paths"].items() for m in ops}
    assert documented == _schema_routes(app.routes)
    assert {p for _, p in documented} >= {
        "/healthz", "/readyz", "/metrics", "/v1/model", "/v1/act", "/v1/score",
        "/v1/score/{job_id}", "/v1/score/{job_id}/result",
    }  # fmt: skip
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            ok = op["responses"].get("200") or op["responses"].get("202")
            assert ok and ok.get("content"), (method, path)
            assert all(c.get("schema") for c in ok["content"].values()), (method, path)
            if method == "post":
                assert op["requestBody"]["content"], path
            if path != "/healthz":
                assert "401" in op["responses"] or path in ("/metrics", "/readyz"), path
    # the msgpack bodies: /v1/act's request as msgpack and multipart, its answer in both forms
    act = doc["paths"]["/v1/act"]["post"]
    body = act["requestBody"]["content"]
    msgpack_req = body["application/msgpack"]["schema"]
    assert msgpack_req["properties"]["audio_rate_hz"]["minimum"] == contract.MIN_AUDIO_RATE_HZ
    assert msgpack_req["properties"]["audio_rate_hz"]["maximum"] == contract.MAX_AUDIO_RATE_HZ
    assert "__nd__" in str(msgpack_req["properties"]["audio"])
    assert "meta" in body["multipart/form-data"]["schema"]["properties"]
    answer = act["responses"]["200"]["content"]
    assert set(answer) == {"application/json", "application/msgpack"}
    schemas = doc["components"]["schemas"]
    assert {"ActResponse", "ModelInfo", "ScoreStatus", "ErrorBody"} <= set(schemas)
    assert set(schemas["ServingCompute"]["properties"]) >= {
        "batch", "batch_max", "batch_wait_ms", "frame_skip",
    }  # fmt: skip


def test_without_a_token_loopback_clients_get_the_document() -> None:
    with serve_in_thread(create_app(Settings(keep_warm="off"))) as url:
        wait_ready(url)
        assert httpx.get(url + "/openapi.json").json()["info"]["version"] == str(
            contract.PROTOCOL_VERSION
        )
        assert httpx.get(url + "/docs").status_code == 200


def test_model_reports_batching_and_frame_skip_and_metrics_label_routes() -> None:
    settings = Settings(
        keep_warm="off", batch=False, batch_max=4, batch_wait_ms=3.5, frame_skip=False
    )
    with serve_in_thread(create_app(settings)) as url:
        wait_ready(url)
        compute = httpx.get(url + "/v1/model").json()["serving"]["compute"]
        assert compute["batch"] is False and compute["batch_max"] == 4
        assert compute["batch_wait_ms"] == 3.5 and compute["frame_skip"] is False
        assert httpx.get(url + "/v1/score/nojob").status_code == 404
        assert httpx.get(url + "/no/such/path").status_code == 404
        text = httpx.get(url + "/metrics").text
    labels = set(re.findall(r'ht_requests_total\{endpoint="([^"]+)",status="(\d+)"\}', text))
    assert ("/v1/score/{job_id}", "404") in labels and ("other", "404") in labels
    assert ("/v1/model", "200") in labels


def test_the_settings_table_lists_exactly_the_settings_fields() -> None:
    """docs/serving.md's table and the typed settings model name the same variables."""
    text = (ROOT / "docs/serving.md").read_text()
    section = text.split("## Settings (environment variables)", 1)[1].split("\n## ", 1)[0]
    documented = set(re.findall(r"^\| `(HT_[A-Z0-9_]+)` \|", section, re.M))
    fields = {"HT_" + name.upper() for name in Settings.model_fields}
    assert documented == fields | {"HT_TOKEN_FILE"}
