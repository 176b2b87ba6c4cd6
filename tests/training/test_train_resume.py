"""eve-train's resume state: safetensors + JSON (never a pickle), atomic, exact, and clear about bad files."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from eve_gym.training.train import RESUME_NAME, ResumeError, _check_resume_matches, load_resume, save_resume


def _parts(seed: int = 0):
    from diffusers.optimization import get_cosine_schedule_with_warmup
    from diffusers.training_utils import EMAModel

    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2, betas=(0.95, 0.999), weight_decay=1e-6)
    sched = get_cosine_schedule_with_warmup(opt, 2, 20)
    ema = EMAModel(net.parameters(), power=0.75, use_ema_warmup=True)
    gen = torch.Generator().manual_seed(seed)
    return net, opt, sched, ema, gen


def _steps(parts, n: int) -> None:
    net, opt, sched, ema, gen = parts
    for _ in range(n):
        x = torch.randn(16, 3, generator=gen)
        loss = (net(x) - x[:, :2]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        ema.step(net.parameters())


def _objects(parts) -> dict:
    net, opt, sched, ema, gen = parts
    return {"model": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
            "ema": ema.state_dict(), "gen": gen.get_state()}


def _restore(parts, objects) -> None:
    net, opt, sched, ema, gen = parts
    net.load_state_dict(objects["model"])
    opt.load_state_dict(objects["opt"])
    sched.load_state_dict(objects["sched"])
    ema.load_state_dict(objects["ema"])
    gen.set_state(objects["gen"])


def test_resume_continues_exactly_and_writes_no_pickle(tmp_path):
    straight = _parts()
    _steps(straight, 10)

    first = _parts()
    _steps(first, 4)
    save_resume(tmp_path, _objects(first), {"iteration": 4, "state": {"history": [{"loss": float("nan")}]}})
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted([RESUME_NAME, "resume-00000004.safetensors"]), names
    json.loads((tmp_path / RESUME_NAME).read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}"))

    again = _parts(seed=123)  # other initial weights: everything must come from the files
    objects, meta = load_resume(tmp_path)
    _restore(again, objects)
    assert meta["iteration"] == 4 and str(meta["state"]["history"][0]["loss"]) == "nan"
    _steps(again, 6)
    for a, b in zip(straight[0].parameters(), again[0].parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(straight[3].shadow_params, again[3].shadow_params):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert straight[2].get_last_lr() == again[2].get_last_lr()


def test_a_legacy_pickle_is_refused_not_loaded(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"x": Evil()}, tmp_path / "resume.pt")
    with pytest.raises(ResumeError, match=r"resume\.pt is a pickle"):
        load_resume(tmp_path)
    assert not marker.exists()


def test_bad_resume_files_name_the_file(tmp_path):
    parts = _parts()
    save_resume(tmp_path, _objects(parts), {"iteration": 1, "state": {}, "model": {"action_dim": 4}})
    tensors = tmp_path / "resume-00000001.safetensors"
    with pytest.raises(ResumeError, match=r"resume\.json was written for another model \(action_dim: saved 4 vs now 7"):
        _check_resume_matches(load_resume(tmp_path)[1], {"action_dim": 7}, tmp_path / RESUME_NAME)
    tensors.write_bytes(tensors.read_bytes()[:-10])
    with pytest.raises(ResumeError, match=r"resume-00000001\.safetensors does not match the SHA-256"):
        load_resume(tmp_path)
    tensors.unlink()
    with pytest.raises(ResumeError, match=r"names resume-00000001\.safetensors, which is missing"):
        load_resume(tmp_path)
    (tmp_path / RESUME_NAME).write_text("{not json")
    with pytest.raises(ResumeError, match=r"resume\.json is not a resume state"):
        load_resume(tmp_path)


_SAVER = textwrap.dedent("""
    import sys, torch
    sys.path.insert(0, {tests!r})
    from test_train_resume import _objects, _parts, _steps
    from eve_gym.training.train import save_resume
    parts = _parts()
    big = {{"pad": torch.zeros(2_000_000)}}  # ~8 MB per save, so that a kill lands inside a write
    it = 0
    while True:
        it += 1
        _steps(parts, 1)
        save_resume({out!r}, {{**_objects(parts), "pad": big}}, {{"iteration": it, "state": {{"it": it}}}})
        print(it, flush=True)
""")


@pytest.mark.slow
def test_a_killed_training_resumes_from_its_last_complete_checkpoint(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    code = _SAVER.format(tests=str(Path(__file__).parent), out=str(out))
    for delay in (1.5, 2.3, 3.1):
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        deadline = time.monotonic() + 300
        while not (out / RESUME_NAME).exists():
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        objects, meta = load_resume(out)  # never a half-written checkpoint
        assert meta["state"]["it"] == meta["iteration"] >= 1
        replay = _parts()
        _steps(replay, meta["iteration"])
        for k, v in replay[0].state_dict().items():
            torch.testing.assert_close(objects["model"][k], v, rtol=0, atol=0)
        assert len(list(out.glob("resume-*.safetensors"))) <= 2
