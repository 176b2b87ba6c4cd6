"""AuditLog context (the episode a call belongs to) and image names that two processes cannot share."""
from __future__ import annotations

import json
import multiprocessing as mp

import numpy as np

from eve_gym.verifiers.audit import AuditLog
from eve_gym.verifiers.base import VerifierOutput


def _out() -> VerifierOutput:
    return VerifierOutput("pivot", np.zeros((4, 2)), choice=1, choice_label="c1", parse_status="ok",
                          image_sent=np.full((8, 8, 3), 9, np.uint8))


def test_context_is_merged_into_every_records_meta(tmp_path):
    log = AuditLog(tmp_path)
    log.context = {"episode_id": 3, "seed": 1003}
    log.record(_out(), {"env_idx": 0, "step": 8})
    line = json.loads(log.calls_path.read_text())
    assert line["meta"] == {"episode_id": 3, "seed": 1003, "env_idx": 0, "step": 8}


def _write_one(folder: str, barrier) -> None:
    log = AuditLog(folder)  # counts the lines already there: none, in both processes
    barrier.wait(60)
    log.record(_out(), {"env_idx": 0})


def test_two_processes_appending_to_one_log_write_different_images(tmp_path):
    # both processes open the log before either writes, so both number their first call 0
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_write_one, args=(str(tmp_path), barrier)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    lines = [json.loads(x) for x in (tmp_path / "verifier_calls.jsonl").read_text().splitlines()]
    images = [x["image"] for x in lines]
    assert len(lines) == 2 and len(set(images)) == 2
    assert all((tmp_path / i).is_file() for i in images)
