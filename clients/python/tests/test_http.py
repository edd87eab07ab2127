"""The server's HTTP endpoints, next to the gRPC API."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
import uuid
from typing import Any

import pytest

from _helpers import FinishedJob, Server


def _get(url: str) -> tuple[int, str, bytes]:
    """(status, content type, body) of a GET; HTTP errors are returned, not raised."""
    try:
        with urllib.request.urlopen(url, timeout=30) as response:
            return response.status, response.headers.get("Content-Type", ""), response.read()
    except urllib.error.HTTPError as err:
        return err.code, err.headers.get("Content-Type", ""), err.read()


def _contains_id(value: Any, job_id: str) -> bool:
    """Whether ``job_id`` appears as a string anywhere in a decoded JSON value."""
    if isinstance(value, dict):
        return any(_contains_id(v, job_id) for v in value.values())
    if isinstance(value, list):
        return any(_contains_id(v, job_id) for v in value)
    return value == job_id


def test_healthz(server: Server) -> None:
    status, _, _ = _get(server.url("/healthz"))
    assert status == 200


def test_jobs_as_json(server: Server, full_period_job: FinishedJob) -> None:
    job_id = full_period_job.job.id
    status, content_type, body = _get(server.url("/api/jobs"))
    assert status == 200 and "json" in content_type
    assert _contains_id(json.loads(body), job_id)

    status, content_type, body = _get(server.url(f"/api/jobs/{job_id}"))
    assert status == 200 and "json" in content_type
    assert _contains_id(json.loads(body), job_id)


def test_result_download_over_http_matches_grpc(server: Server, full_period_job: FinishedJob) -> None:
    status, _, body = _get(server.url(f"/api/jobs/{full_period_job.job.id}/result.mcap"))
    assert status == 200
    assert body == full_period_job.data


@pytest.mark.parametrize("path", ["/api/jobs/{id}", "/api/jobs/{id}/result.mcap"])
def test_unknown_job_is_404(server: Server, path: str) -> None:
    status, _, _ = _get(server.url(path.format(id=uuid.uuid4())))
    assert status == 404
