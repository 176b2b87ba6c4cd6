"""Tests for eve_gym.verifiers.audit.AuditLog: the JSONL record, images, and no API key anywhere."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from eve_gym.verifiers.audit import AuditLog
from eve_gym.verifiers.base import VerifierOutput, verify
from eve_gym.verifiers.client import VLMClient
from eve_gym.verifiers.pivot import PivotVerifier

SECRET = "sk-audit-SECRET-9876543210"
FIELDS = {
    "index",
    "time",
    "verifier",
    "choice",
    "choice_label",
    "abstained",
    "parse_status",
    "latency_s",
    "endpoint",
    "error",
    "reasoning",
    "prompt",
    "raw_reply",
    "image",
    "legibility",
    "meta",
}


def test_audit_log_writes_fields_and_image(tmp_path) -> None:
    image = np.random.default_rng(0).integers(0, 255, (32, 48, 3), dtype=np.uint8)
    out = VerifierOutput(
        "oracle-pivot",
        np.zeros((2, 2), np.float32),
        choice=3,
        choice_label="cyan",
        reasoning="closest",
        raw_reply="{}",
        latency_s=0.25,
        prompt="p",
        image_sent=image,
    )
    log = AuditLog(tmp_path / "run")
    log.record(out, {"env_idx": np.int64(1), "step": 8, "goal": np.array([0.1, 0.2])})
    log.record(VerifierOutput("primitive", None, parse_status="error", error="timeout"), {"env_idx": 0})
    lines = [json.loads(x) for x in (tmp_path / "run" / "verifier_calls.jsonl").read_text().splitlines()]
    assert [set(x) for x in lines] == [FIELDS, FIELDS] and [x["index"] for x in lines] == [0, 1]
    first, second = lines
    assert (
        first["choice"] == 3
        and first["choice_label"] == "cyan"
        and first["meta"] == {"env_idx": 1, "step": 8, "goal": [0.1, 0.2]}
    )
    assert first["image"] == f"verifier_images/000000_p{os.getpid()}_oracle-pivot.png" and second["image"] is None
    assert second["abstained"] and second["error"] == "timeout"
    saved = cv2.cvtColor(cv2.imread(str(tmp_path / "run" / first["image"])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(saved, image)
    assert AuditLog(tmp_path / "run").record(out, {})["index"] == 2  # appends to an existing log


def test_audit_log_scrubs_the_key_even_if_a_reply_contains_it(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EVE_VLM_API_KEY", SECRET)
    AuditLog(tmp_path).record(VerifierOutput("pivot", None, raw_reply=f"echo {SECRET}"), {})
    assert SECRET not in (tmp_path / "verifier_calls.jsonl").read_text()


@pytest.mark.vlm
@pytest.mark.parametrize("behaviour", ["valid", "http400", "malformed"])
def test_api_key_never_reaches_audit_files(make_server, make_input, monkeypatch, tmp_path, behaviour) -> None:
    monkeypatch.setenv("EVE_VLM_API_KEY", SECRET)
    server = make_server(replies=behaviour)
    inp = make_input()
    out = verify(PivotVerifier(VLMClient([server.base_url], "m", max_retries=0)), inp)
    AuditLog(tmp_path).record(out, inp.meta)
    assert server.requests[0]["headers"]["authorization"] == f"Bearer {SECRET}"
    for path in tmp_path.rglob("*"):
        if path.is_file():
            assert SECRET.encode() not in path.read_bytes(), path
