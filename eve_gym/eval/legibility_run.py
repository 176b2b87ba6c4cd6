"""``eve-eval legibility-run``: legibility of the Pivot and Primitive prompt images over a real run, before and
after framing.

Runs the oracle ``always`` arm (oracle Pivot + Primitive at every replan, weights 0.3 / 0.7, guided
incorporation, as ``eve-eval --arms always``) and, beside the oracle, two probes that draw each
call's Pivot and Primitive prompt images exactly as the VLM verifiers would, measure them
(:func:`eve_gym.ops.legibility.legibility`) and abstain (abstentions never enter the aggregation,
so the run's trajectories are the oracle arm's). Each call is measured twice on the same state:

* ``legibility-pivot`` / ``legibility-primitive``: the framed verifier view (what is sent now);
* ``sensor-pivot`` / ``sensor-primitive``: the sensor camera as configured, with
  ``select_diverse``'s paths (the view before this change: same camera pose, the sensor's own
  intrinsics; no depth test, so their visible fraction is the in-frame fraction).

With ``--pixel``, two more probes ask the image-only ``pixel`` server through the VLM path
(PivotVerifier / PrimitiveVerifier -> VLMClient -> HTTP) and an oracle on the same input, and
record both choices: ``agreement`` in the output (per call, same candidate index / primitive).

Writes ``<out>/verifier_calls/<task>__always/`` (the audit log, with the framed images) and
``<out>/legibility.json`` (task -> arm -> probe -> summary, as in ``summary.json``), and prints it.

    nice -n 10 eve-eval legibility-run --task PickCube-v1@qpos0.1 --episodes 10 \
        --seed 1000 --out outputs/legibility/PickCube-v1_qpos0.1

``eve-report legibility-agreement`` reads the ``--pixel`` runs' calls.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from eve_gym.eval.build import build
from eve_gym.ops.legibility import legibility
from eve_gym.ops.selection import select_diverse
from eve_gym.tasks.registry import get_task
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain
from eve_gym.verifiers.factory import make_verifier
from eve_gym.verifiers.legibility import legibility_by_arm
from eve_gym.verifiers.pivot import PivotVerifier, project_points, render_pivot_image
from eve_gym.verifiers.primitive import PRIMITIVE_MARKS, primitive_displacement, render_primitive_image
from eve_gym.wrappers import nominal_chunk

__all__ = ["AgreementProbe", "LegibilityProbe", "agreement", "main"]


class LegibilityProbe:
    """Draws one prompt image (Pivot or Primitive) per call, measures it, abstains."""

    uses_candidates = True

    def __init__(self, kind: str, view: str, num_paths: int = 5) -> None:
        self.kind, self.view, self.num_paths = kind, view, num_paths
        self.name = f"{'legibility' if view == 'framed' else 'sensor'}-{kind}"

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        cam = next(iter(inp.camera_params))
        if self.view == "framed":
            if self.kind == "pivot":  # what PivotVerifier draws: its spacing rule in this view
                idx = PivotVerifier(None, num_paths=self.num_paths, camera=cam).select(inp)
                image, leg = render_pivot_image(inp, idx, camera=cam, with_legibility=True)
            else:
                key = cam + ":context" if cam + ":context" in inp.images else cam
                image, leg, _, _ = render_primitive_image(inp, camera=key)
            out = abstain(self.name, "abstain", image_sent=image)
        else:  # the sensor's own intrinsics, same pose: the view before framing
            k0 = np.asarray(inp.meta["view"]["sensor_intrinsic_cv"], np.float64)
            e = np.asarray(inp.camera_params[cam]["extrinsic_cv"], np.float64)
            size = inp.images[cam].shape[:2]
            if self.kind == "pivot":
                paths = inp.paths[select_diverse(inp.candidates, self.num_paths)]
            else:
                tcp = np.asarray(inp.tcp_pose[:3], np.float64)
                paths = [np.stack([tcp, tcp + primitive_displacement(n, e, 0.05)[0]]) for n in PRIMITIVE_MARKS]
            px = [project_points(np.asarray(p, np.float64), k0, e) for p in paths]
            named = {n: project_points(np.asarray(m["pos"], np.float64)[None], k0, e)[0]
                     for n, m in inp.landmarks.items()}
            leg = legibility(px, size=size, named_px=named)
            out = abstain(self.name, "abstain")
        out.legibility = leg
        return out


class AgreementProbe:
    """Asks the `pixel` server through the real VLM path (PivotVerifier / PrimitiveVerifier ->
    VLMClient -> HTTP) and, on the same input, an oracle of the same kind; records both choices
    and abstains (so the run stays the oracle arm)."""

    def __init__(self, kind: str, task, seed: int) -> None:
        self.kind, self.name, self.uses_candidates = kind, f"pixel-{kind}", kind == "pivot"
        self.inner = make_verifier("pixel", kind, task=task, seed=seed, timeout_s=120.0)
        self.client = self.inner.client
        self.oracle = make_verifier("oracle", kind, task=task, seed=seed)

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        px = await self.inner.averify(inp)
        ref = await self.oracle.averify(inp)
        leg = dict(px.legibility or {})
        drawn = self.inner.select(inp).tolist() if self.kind == "pivot" else None
        leg.update(pixel_choice=px.choice_label, oracle_choice=ref.choice_label, pixel_index=int(px.choice),
                   oracle_index=int(ref.choice), agree=bool(px.choice == ref.choice),
                   oracle_in_drawn=None if drawn is None else bool(ref.choice in drawn))
        out = abstain(self.name, "abstain", image_sent=px.image_sent, prompt=px.prompt, raw_reply=px.raw_reply,
                      reasoning=px.reasoning, endpoint=px.endpoint)
        out.legibility = leg
        return out


def agreement(out: Path) -> dict:
    """Per probe: calls, fraction where the pixel verifier chose what the oracle chose (and, for Pivot,
    where the oracle's choice was among the drawn paths)."""
    rows: dict[str, list] = {}
    for f in (out / "verifier_calls").glob("*/verifier_calls.jsonl"):
        for line in f.read_text().splitlines():
            r = json.loads(line)
            if str(r.get("verifier", "")).startswith("pixel-") and r.get("legibility"):
                rows.setdefault(r["verifier"], []).append(r["legibility"])
    res = {}
    for name, ls in rows.items():
        res[name] = {"calls": len(ls), "agree": round(float(np.mean([x["agree"] for x in ls])), 4),
                     "pixel_none": round(float(np.mean([x["pixel_choice"] == "none" for x in ls])), 4)}
        if name == "pixel-pivot":
            res[name]["oracle_in_drawn"] = round(float(np.mean([bool(x["oracle_in_drawn"]) for x in ls])), 4)
    return res


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="eve-eval legibility-run",
                                description="legibility of the Pivot and Primitive prompt images over a real run")
    p.add_argument("--task", default="PickCube-v1@qpos0.1")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--num-candidates", type=int, default=40)
    p.add_argument("--sensor-size", type=int, default=512)
    p.add_argument("--out", default="outputs/legibility")
    p.add_argument("--pixel", action="store_true",
                   help="also ask the pixel server (VLM path) and an oracle on every call: choice agreement")
    a = p.parse_args(argv)
    torch.set_num_threads(1)

    task, _ = get_task(a.task)  # the adapter the builder steers with (make_task_env returns this one)
    probes = [LegibilityProbe(k, v) for v in ("framed", "sensor") for k in ("pivot", "primitive")]
    if a.pixel:
        probes += [AgreementProbe(k, task, a.seed) for k in ("pivot", "primitive")]
    out = Path(a.out)
    # the oracle `always` arm as this command has always run it: make_steered's STAC settings (cumulative, every 4,
    # threshold 0) and guidance over every denoising step; the probes beside it at weight 0
    env = build(a.task, "always", verifiers="oracle", out_dir=str(out), extra_verifiers=probes, seed=a.seed,
                num_candidates=a.num_candidates, sensor_size=a.sensor_size, guidance_steps=None, mode="cumulative",
                every=4, stac_threshold=0.0).env
    for ep in range(a.episodes):
        _, info = env.reset(seed=a.seed + ep, options={"reconfigure": True})
        while True:
            _, _, term, trunc, info = env.step(nominal_chunk(info))
            if bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()):
                break
        print(f"episode {ep}: success_once={bool(info['eve']['episode']['success_once'][0])}", flush=True)
    env.close()
    summary = legibility_by_arm(out, [a.task])
    meta = {"task": a.task, "episodes": a.episodes, "seeds": [a.seed, a.seed + a.episodes - 1],
            "num_candidates": a.num_candidates, "sensor_size": a.sensor_size, "legibility": summary,
            "agreement": agreement(out)}
    (out / "legibility.json").write_text(json.dumps(meta, indent=1))
    print(json.dumps(meta, indent=1))
