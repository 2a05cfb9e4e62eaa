"""The policy server (FastAPI): `uvicorn ht_service:app`, or `python -m ht_service.server`.

See docs/serving.md (settings) and docs/protocol.md (the HTTP and WebSocket protocol).
"""
