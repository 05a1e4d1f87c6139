"""At the edge, before any work: a refused request is answered before its body is read; request headers are bounded;
with a read token, /metrics, the details of /v1/ready and Server-Timing are only for clients that send it."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from tests.service.conftest import ADMIN, READER, npy_bytes
from tests.service.test_durability import Server
from vxp.bench.faults import exchange

BOUNDARY = "vxpboundary"
CHUNK = 64 * 1024
STREAMED = 256  # chunks of a streamed upload: 16 MiB, all of which FastAPI reads before running the dependencies


def multipart_head(field: str, filename: str) -> bytes:
    return (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{field}\"; filename=\"{filename}\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode()


def call(app, method: str, path: str, headers: dict[str, str], chunks: list[bytes]) -> tuple[int, int]:
    """Send a request to the ASGI app with its body in chunks; (status, body bytes the app received)."""
    pending = list(chunks)
    consumed = 0
    status = 0

    async def receive() -> dict:
        nonlocal consumed
        if not pending:
            await asyncio.sleep(3600)  # the body is over; a disconnect never comes
        chunk = pending.pop(0)
        consumed += len(chunk)
        return {"type": "http.request", "body": chunk, "more_body": bool(pending)}

    async def send(event: dict) -> None:
        nonlocal status
        if event["type"] == "http.response.start":
            status = event["status"]

    raw = [(k.lower().encode(), v.encode()) for k, v in headers.items()]
    raw.append((b"content-type", f"multipart/form-data; boundary={BOUNDARY}".encode()))
    raw.append((b"content-length", str(sum(map(len, chunks))).encode()))
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "path": path,
             "raw_path": path.encode(), "query_string": b"", "root_path": "", "scheme": "http", "headers": raw,
             "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}
    asyncio.run(app(scope, receive, send))
    return status, consumed


def upload(field: str, filename: str, payload: bytes) -> list[bytes]:
    tail = f"\r\n--{BOUNDARY}--\r\n".encode()
    return [multipart_head(field, filename), *(payload[i:i + CHUNK] for i in range(0, len(payload), CHUNK)), tail]


@pytest.mark.parametrize(("method", "path", "token", "status"), [
    ("POST", "/v1/maps/m/places/bulk", None, 401),  # anonymous bulk upload
    ("POST", "/v1/maps/m/places", READER, 403),  # a write with the read token
    ("POST", "/v1/encode", "wrong", 403),  # a query with a wrong token
    ("POST", "/v1/maps/m/query", None, 401),
])
def test_a_refused_request_is_answered_before_its_body_is_read(make_client, method, path, token, status) -> None:
    app = make_client(read_token=READER).app
    headers = {"authorization": f"Bearer {token}"} if token else {}
    field = "archive" if path.endswith("bulk") else "file"
    assert call(app, method, path, headers, upload(field, "x.bin", bytes(CHUNK * STREAMED))) == (status, 0)


def test_an_authorised_request_is_read_as_before(make_client) -> None:
    app = make_client(read_token=READER).app
    chunks = upload("file", "c.npy", npy_bytes(0))
    sent = sum(map(len, chunks))
    assert call(app, "POST", "/v1/encode", {"authorization": f"Bearer {READER}"}, chunks) == (200, sent)


@pytest.fixture(scope="module")
def server(artifacts: Path, tmp_path_factory: pytest.TempPathFactory):
    """`vxp serve` in a subprocess on the default HTTP parser, with a read token."""
    folder = tmp_path_factory.mktemp("edge")
    running = Server(artifacts, folder / "store", folder / "server.log")
    running.env["VXP_READ_TOKEN"] = READER
    running.start()
    yield running
    running.stop()


def test_an_anonymous_upload_is_refused_before_its_body_is_sent(server) -> None:
    """Headers announcing a 1 GiB archive, and no body: the 401 comes without waiting for it."""
    answer = exchange(server.url, b"POST /v1/maps/m/places/bulk HTTP/1.1\r\nHost: x\r\nContent-Length: 1073741824\r\n"
                      b"Content-Type: multipart/form-data; boundary=b\r\n\r\n")
    assert answer.startswith(b"HTTP/1.1 401"), answer


@pytest.mark.parametrize("size", [1 << 20, 64 << 20])
def test_oversized_headers_are_refused_and_the_server_goes_on(server, size: int) -> None:
    header = b"X-Filler: " + b"a" * size + b"\r\n"
    answer = exchange(server.url, b"GET /v1/health HTTP/1.1\r\nHost: x\r\n" + header + b"\r\n")
    assert answer == b"" or answer.startswith(b"HTTP/1.1 431"), answer[:200]  # refused, or closed mid-send
    assert exchange(server.url, b"GET /v1/health HTTP/1.1\r\nHost: x\r\n\r\n").startswith(b"HTTP/1.1 200")


def test_headers_within_the_bound_are_served(server) -> None:
    header = b"X-Filler: " + b"a" * (32 << 10) + b"\r\n"  # beyond h11's own default (16 KiB), within 64 KiB
    answer = exchange(server.url, b"GET /v1/health HTTP/1.1\r\nHost: x\r\n" + header + b"\r\n")
    assert answer.startswith(b"HTTP/1.1 200")


def test_h11_refuses_oversized_headers_too(artifacts: Path, tmp_path: Path) -> None:
    """h11 holds at most VXP_MAX_HEADER_BYTES of an incomplete header section (and one read beyond): 400."""
    running = Server(artifacts, tmp_path / "store", tmp_path / "server.log")
    running.args += ["--http", "h11"]
    running.start()
    try:
        big = b"GET /v1/health HTTP/1.1\r\nHost: x\r\nX-Filler: " + b"a" * (1 << 20) + b"\r\n\r\n"
        answer = exchange(running.url, big)
        assert answer == b"" or answer.startswith(b"HTTP/1.1 400"), answer[:200]
        assert exchange(running.url, b"GET /v1/health HTTP/1.1\r\nHost: x\r\n\r\n").startswith(b"HTTP/1.1 200")
    finally:
        running.stop()


def test_with_a_read_token_metrics_and_ready_details_need_it(make_client) -> None:
    client = make_client(read_token=READER)
    assert client.get("/metrics").status_code == 401
    assert client.get("/metrics", headers={"Authorization": "Bearer wrong"}).status_code == 403
    for token in (READER, ADMIN):
        assert client.get("/metrics", headers={"Authorization": f"Bearer {token}"}).status_code == 200
    anonymous = client.get("/v1/ready")
    assert (anonymous.status_code, anonymous.json()) == (200, {"ready": True})  # a probe learns nothing else
    assert client.get("/v1/ready", headers={"Authorization": "Bearer wrong"}).json() == {"ready": True}
    detailed = client.get("/v1/ready", headers={"Authorization": f"Bearer {READER}"}).json()
    assert {"model_hash", "method", "descriptor_dim", "image_encoder", "maps"} <= set(detailed)


def test_with_a_read_token_server_timing_goes_only_to_readers(make_client) -> None:
    client = make_client(read_token=READER)
    assert "server-timing" not in client.get("/v1/health").headers
    assert "server-timing" not in client.get("/v1/maps").headers  # a 401
    assert "server-timing" in client.get("/v1/health", headers={"Authorization": f"Bearer {READER}"}).headers


def test_without_a_read_token_all_stays_open(client) -> None:
    assert client.get("/metrics").status_code == 200
    ready = client.get("/v1/ready")
    assert "model_hash" in ready.json() and "server-timing" in ready.headers
