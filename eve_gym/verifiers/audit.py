"""AuditLog: one JSON line per verifier call, plus the image exactly as annotated for the VLM.

Files under `out_dir`:

`verifier_calls.jsonl`, one object per `record()` call, appended and flushed at once:
    - `index` (int): 0-based call number within this log (continues an existing file).
    - `time` (float): Unix time of the record.
    - `verifier` (str): the verifier's name ("pivot", "primitive", "oracle-pivot", ...).
    - `choice` (int): candidate or primitive index, -1 = abstained.
    - `choice_label` (str): colour, primitive name, or "none".
    - `abstained` (bool): no trajectory was returned.
    - `parse_status` (str): "ok", "repaired", "failed", "abstain" or "error".
    - `latency_s` (float): wall time of the verifier call.
    - `endpoint` (str | null): base URL that answered.
    - `error` (str | null): why the call failed, null otherwise.
    - `reasoning` (str): the VLM's rationale ("" if none).
    - `prompt` (str | null): the prompt text as sent.
    - `raw_reply` (str): the reply text as received.
    - `image` (str | null): path of the image-as-sent PNG relative to `out_dir`, null if none.
    - `legibility` (object | null): what the image carried (path lengths and separations in px,
      visible fractions, named objects in frame; `eve_gym.ops.legibility`), null if not measured.
    - `meta` (object): the caller's `inp_meta` (env_idx, episode_id, step, task, ...); numpy
      values become lists or numbers, anything else not JSON-serialisable becomes its `str`.

`verifier_images/<index:06d>_p<pid>_<verifier>.png`: the `image_sent` (RGB, overlays drawn, before
the client's resizing). The process id keeps the names of several worker processes appending to one
log apart (each numbers its calls from the lines it found at start).

`context` (a dict the caller sets, e.g. ``{"episode_id": 3, "seed": 1003}`` before each episode) is
merged under every record's `meta`, so a call can be matched to its episode whatever the process.

Nothing here ever holds the API key: the log never sees request headers, and as a second guard
every string is scrubbed of the value of the `api_key_env` environment variable ("[REDACTED]").

Example:
    >>> import json, tempfile
    >>> from eve_gym.verifiers.base import VerifierOutput
    >>> with tempfile.TemporaryDirectory() as d:
    ...     log = AuditLog(d)
    ...     _ = log.record(VerifierOutput("pivot", None, parse_status="abstain"), {"env_idx": 0, "step": 8})
    ...     line = json.loads(log.calls_path.read_text())
    >>> line["verifier"], line["choice"], line["meta"]
    ('pivot', -1, {'env_idx': 0, 'step': 8})

Change logs:
    0.1.0: first version.
    0.1.0: `context` merged into `meta`; image names carry the process id (two workers appending to
        one log wrote the same image names).
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from eve_gym.runs import append_line, write_file_atomic
from eve_gym.verifiers.base import VerifierOutput

__all__ = ["AuditLog"]

logger = logging.getLogger(__name__)

CALLS_FILE = "verifier_calls.jsonl"
IMAGES_DIR = "verifier_images"


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if hasattr(value, "tolist") and callable(value.tolist):  # torch tensors without importing torch
        return value.tolist()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


class AuditLog:
    """Append-only record of verifier calls; see the module docstring for the file format.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     AuditLog(d).calls_path.name
        'verifier_calls.jsonl'

    Change logs:
        0.1.0: first version.
    """

    def __init__(self, out_dir: str | os.PathLike[str], *, api_key_env: str = "EVE_VLM_API_KEY") -> None:
        """Create `out_dir` and its image folder (an existing log is appended to).

        Args:
            out_dir: where `verifier_calls.jsonl` and `verifier_images/` go.
            api_key_env: the client's API-key variable, whose value is scrubbed from every string.
        """
        self.out_dir = Path(out_dir)
        self.calls_path = self.out_dir / CALLS_FILE
        self.images_dir = self.out_dir / IMAGES_DIR
        self.images_dir.mkdir(parents=True, exist_ok=True)
        self.api_key_env = api_key_env
        self._lock = threading.Lock()
        self._index = self._count_existing()
        self.context: dict[str, Any] = {}

    def _count_existing(self) -> int:
        if not self.calls_path.exists():
            return 0
        with self.calls_path.open(encoding="utf-8") as f:
            return sum(1 for line in f if line.strip())

    def _scrub(self, text: str) -> str:
        key = os.environ.get(self.api_key_env)
        return text.replace(key, "[REDACTED]") if key else text

    def record(self, output: VerifierOutput, inp_meta: dict[str, Any] | None = None) -> dict[str, Any]:
        """Append one call (and its image, if any); returns the JSON object written.

        Args:
            output: the verifier's answer, abstentions included.
            inp_meta: the `VerifierInput.meta` of the call (env_idx, episode_id, step, task, ...).
        """
        with self._lock:
            index = self._index
            self._index += 1
            image_rel = None
            if output.image_sent is not None:
                name = re.sub(r"[^A-Za-z0-9_.-]", "_", output.verifier)
                image_rel = f"{IMAGES_DIR}/{index:06d}_p{os.getpid()}_{name}.png"
                bgr = cv2.cvtColor(np.asarray(output.image_sent, np.uint8), cv2.COLOR_RGB2BGR)
                ok, png = cv2.imencode(".png", bgr)
                if ok:  # NOTE: written by us, not cv2.imwrite, so that a full disk raises (DiskFull)
                    write_file_atomic(self.out_dir / image_rel, png.tobytes())
                else:
                    logger.warning("could not encode %s", image_rel)
                    image_rel = None
            entry = {
                "index": index,
                "time": time.time(),
                "verifier": output.verifier,
                "choice": int(output.choice),
                "choice_label": output.choice_label,
                "abstained": output.abstained,
                "parse_status": output.parse_status,
                "latency_s": float(output.latency_s),
                "endpoint": output.endpoint,
                "error": output.error,
                "reasoning": output.reasoning,
                "prompt": output.prompt,
                "raw_reply": output.raw_reply,
                "image": image_rel,
                "legibility": _jsonable(getattr(output, "legibility", None)),
                "meta": _jsonable({**self.context, **(inp_meta or {})}),
            }
            line = self._scrub(json.dumps(entry, ensure_ascii=False))
            append_line(self.calls_path, line + "\n", fsync=False)  # whole or not at all (a full disk)
        return json.loads(line)
