"""``eve-train``: train a diffusion or flow-matching chunk policy on ManiSkill3 demos.

AdamW + cosine schedule with warm-up, EMA weights (power 0.75), periodic closed-loop success
evaluation of the EMA model, seeded, resumable (a run may outlive one working session: rerun the
same command). The resume state is never a pickle: its tensors (weights, EMA, optimizer moments,
the sampling generator) are in ``<out>/resume-<iteration>.safetensors`` and the rest in
``<out>/resume.json``, which names that file and its SHA-256 and is replaced atomically last, so a
training killed at any moment resumes from its last complete checkpoint. A legacy ``resume.pt``
is refused, not unpickled. Writes ``<out>/best/`` (config.json, model.safetensors,
card.json, README.md), the checkpoint with the best periodic success, evaluated at the end on
``final_eval_episodes`` held-out seeds with a Wilson 95% interval.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from diffusers.training_utils import EMAModel
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from eve_gym.envs import make_env, state_layout
from eve_gym.policies.cards import weights_sha256
from eve_gym.policies.configuration import GUIDANCE_SCALE_BY_FAMILY, PolicyConfig
from eve_gym.policies.factory import get_policy_class, load_policy
from eve_gym.policies.normalize import MinMaxNormalizer
from eve_gym.policies.vision import fit_normalizers, load_pixel_policy, make_pixel_policy, random_shift
from eve_gym.stats import wilson_interval
from eve_gym.training.config import TrainConfig, check_config, eval_env_id
from eve_gym.training.demos import demo_files
from eve_gym.training.rollout import evaluate_policy

__all__ = ["RESUME_NAME", "ResumeError", "TrainConfig", "load_resume", "replan_seconds", "save_resume", "train"]

RESUME_NAME = "resume.json"

logger = logging.getLogger(__name__)


class ResumeError(ValueError):
    """A resume state that cannot be used; the message names the file."""


def _pack(obj: Any, key: str, tensors: dict[str, torch.Tensor]) -> Any:
    """JSON-able structure of ``obj``; its tensors go to ``tensors`` under path-like keys."""
    if isinstance(obj, torch.Tensor):
        tensors[key] = obj.detach().cpu().contiguous().clone()
        return {"__tensor__": key}
    if isinstance(obj, dict):
        return {"__dict__": [[k, _pack(v, f"{key}.{k}", tensors)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_pack(v, f"{key}.{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_pack(v, f"{key}.{i}", tensors) for i, v in enumerate(obj)]
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"resume state: cannot store {type(obj).__name__} at {key}")


def _unpack(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, list):
        return [_unpack(v, tensors) for v in obj]
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__dict__" in obj:
            return {k: _unpack(v, tensors) for k, v in obj["__dict__"]}
        if "__tuple__" in obj:
            return tuple(_unpack(v, tensors) for v in obj["__tuple__"])
        if "__float__" in obj:
            return float(obj["__float__"])
    return obj


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_bytes(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_resume(out: str | os.PathLike[str], objects: dict[str, Any], meta: dict[str, Any]) -> Path:
    """Writes a resume checkpoint of ``objects`` (name -> state dict) with ``meta`` (JSON); returns resume.json.

    Order: ``resume-<iteration>.safetensors`` atomically, then ``resume.json`` (naming it, with its
    SHA-256) atomically, then older ``resume-*.safetensors`` are removed. A kill at any point leaves
    a ``resume.json`` that names a complete tensor file.
    """

    out = Path(out)
    tensors: dict[str, torch.Tensor] = {}
    structure = {name: _pack(state, name, tensors) for name, state in objects.items()}
    name = f"resume-{int(meta.get('iteration', 0)):08d}.safetensors"
    _atomic_bytes(out / name, lambda tmp: save_file(tensors, tmp))
    doc = {"format": 1, "tensors": name, "sha256": _sha256(out / name), "meta": _pack(meta, "meta", {}),
           "state": structure}
    text = json.dumps(doc, indent=1, allow_nan=False)
    _atomic_bytes(out / RESUME_NAME, lambda tmp: Path(tmp).write_text(text))
    for old in out.glob("resume-*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)
    return out / RESUME_NAME


def load_resume(out: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """``(objects, meta)`` of the last complete checkpoint in ``out``; None when there is none.

    Raises:
        ResumeError: naming the file: a legacy pickle ``resume.pt``, an unreadable ``resume.json``, a
            tensor file that is missing, truncated or not the one ``resume.json`` was written with.
    """

    out = Path(out)
    path = out / RESUME_NAME
    if not path.is_file():
        if (out / "resume.pt").exists():
            raise ResumeError(f"{out / 'resume.pt'} is a pickle from an older eve-train; it is never loaded "
                              "(loading a pickle runs its code): delete it to train from scratch")
        return None
    try:
        doc = json.loads(path.read_text())
        tensor_file = out / doc["tensors"]
        expected = doc["sha256"]
    except (ValueError, KeyError, TypeError) as e:
        raise ResumeError(f"{path} is not a resume state ({e})") from None
    if not tensor_file.is_file():
        raise ResumeError(f"{path} names {tensor_file.name}, which is missing")
    if _sha256(tensor_file) != expected:
        raise ResumeError(f"{tensor_file} does not match the SHA-256 recorded in {path} (truncated or replaced)")
    try:
        tensors = load_file(str(tensor_file))
    except (SafetensorError, OSError) as e:
        raise ResumeError(f"{tensor_file} is unreadable: {e}") from None
    try:
        objects = {k: _unpack(v, tensors) for k, v in doc["state"].items()}
    except KeyError as e:
        raise ResumeError(f"{tensor_file} lacks tensor {e} named in {path}") from None
    return objects, _unpack(doc["meta"], {})


def _check_resume_matches(meta: dict, expect: dict, path: Path) -> None:
    """The resumed run's model facts (dims, policy type, sizes) equal this run's."""
    bad = {k: (meta.get("model", {}).get(k), v) for k, v in expect.items() if meta.get("model", {}).get(k) != v}
    if bad:
        detail = ", ".join(f"{k}: saved {a!r} vs now {b!r}" for k, (a, b) in bad.items())
        raise ResumeError(f"{path} was written for another model ({detail}); use another --out or delete it")


def gripper_index(env, space) -> int | None:
    """The gripper's action dim from the agent's controller layout (ManiSkill's combined controller: arm,
    gripper, body, base in order); -1 when it is the last dim (the Panda), None when there is no gripper.

    Fetch's pd_joint_delta_pos is arm 7, gripper 1, body 3, base 2: index 7 (the last dim is the base's yaw).
    """
    ctrls = getattr(getattr(env.unwrapped.agent, "controller", None), "controllers", None)
    if not ctrls:
        return -1
    offset = 0
    for name, c in ctrls.items():
        if "gripper" in name:
            return -1 if offset == space.shape[0] - 1 else offset
        offset += math.prod(c.single_action_space.shape)
    return None


PIXEL_ENCODER = {"feature_dim": 64, "num_keypoints": 16}
"""The image encoder of ``obs_mode="rgb"`` policies (its ``channels`` is ``TrainConfig.encoder_channels``)."""


def _trainable(model, freeze_encoder: bool = False) -> list[torch.nn.Parameter]:
    """The parameters the optimiser and the EMA follow: the denoiser, and the image encoder of a pixel policy
    unless it is frozen."""
    params = list(model.net.parameters())
    if hasattr(model, "image_encoder") and not freeze_encoder:
        params += list(model.image_encoder.parameters())
    return params


def init_image_encoder(model, folder: str | os.PathLike[str]) -> None:
    """Copies the image encoder of the pixel checkpoint ``folder`` into ``model`` (a pixel policy).

    Raises ValueError naming what differs when the camera layout or the encoder's size is not ``model``'s.
    """

    source = load_pixel_policy(folder)
    if source.layout != model.layout:
        raise ValueError(f"`init_encoder` {folder} sees {source.layout}, this policy {model.layout}")
    if source.encoder_config != model.encoder_config:
        raise ValueError(f"`init_encoder` {folder} has encoder {source.encoder_config}, this policy "
                         f"{model.encoder_config}")
    model.image_encoder.load_state_dict(source.image_encoder.state_dict())


def _env_facts(cfg: TrainConfig) -> dict:
    env = make_env(cfg.env_id, control_mode=cfg.control_mode, render_mode=None)
    env.reset(seed=0)
    layout = state_layout(env)
    space = env.unwrapped.single_action_space
    raw_dim = sum(s.stop - s.start for s in layout.values())
    grip = gripper_index(env, space)
    env.close()
    drop = set(range(layout["agent/qvel"].start, layout["agent/qvel"].stop)) if cfg.drop_qvel else set()
    grasp = layout.get("extra/is_grasped")
    return {"obs_dim_raw": raw_dim, "obs_keep": [i for i in range(raw_dim) if i not in drop],
            "is_grasped_index": grasp.start if grasp else None, "gripper_index": grip,
            "action_low": [float(x) for x in space.low], "action_high": [float(x) for x in space.high]}


def _build(cfg: TrainConfig, facts: dict, data, layout=None):
    if layout is not None:  # obs_mode="rgb": image + proprioception

        obs_n, act_n = fit_normalizers(data, layout)
        return make_pixel_policy(layout, policy_type=cfg.policy_type, env_id=eval_env_id(cfg),
                                 control_mode=cfg.control_mode, action_dim=len(facts["action_low"]),
                                 action_low=facts["action_low"], action_high=facts["action_high"],
                                 n_obs_steps=cfg.n_obs_steps, chunk_size=cfg.chunk_size,
                                 n_action_steps=cfg.n_action_steps, down_dims=list(cfg.down_dims),
                                 num_inference_steps=cfg.num_inference_steps,
                                 gripper_index=facts.get("gripper_index", -1),
                                 encoder={**PIXEL_ENCODER, "channels": cfg.encoder_channels},
                                 obs_normalizer=obs_n, action_normalizer=act_n)
    pcfg = PolicyConfig(policy_type=cfg.policy_type, env_id=cfg.env_id, control_mode=cfg.control_mode,
                        obs_dim_raw=facts["obs_dim_raw"], obs_keep=facts["obs_keep"],
                        action_dim=len(facts["action_low"]), action_low=facts["action_low"],
                        action_high=facts["action_high"], n_obs_steps=cfg.n_obs_steps,
                        chunk_size=cfg.chunk_size, n_action_steps=cfg.n_action_steps,
                        down_dims=list(cfg.down_dims), num_inference_steps=cfg.num_inference_steps,
                        gripper_index=facts.get("gripper_index", -1))
    keep = torch.tensor(pcfg.obs_keep)
    obs_n = MinMaxNormalizer.fit(data.obs[:, -1][:, keep], min_range=pcfg.obs_min_range)
    act_n = MinMaxNormalizer.fit(data.actions.reshape(-1, pcfg.action_dim), min_range=pcfg.action_min_range)
    return get_policy_class(cfg.policy_type)(pcfg, obs_n, act_n)


def train(cfg: TrainConfig) -> Path:
    """Runs (or resumes) training; returns the ``best/`` checkpoint folder."""

    from eve_gym.training.dataset import load_demos, load_pixel_demos  # noqa: PLC0415  optional extra: demos (h5py)

    check_config(cfg)
    torch.set_num_threads(cfg.num_threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    eval_id = eval_env_id(cfg)
    files = demo_files(cfg.demos_dir, cfg.env_id, cfg.control_mode, obs_mode=cfg.obs_mode)
    if not files:
        raise FileNotFoundError(f"no {cfg.obs_mode} demos for {cfg.env_id} / {cfg.control_mode} under "
                                f"{cfg.demos_dir}: run `eve-demos --env {cfg.env_id} --control-mode "
                                f"{cfg.control_mode} --obs-mode {cfg.obs_mode}`")
    facts = _env_facts(cfg)
    layout = None
    if cfg.obs_mode == "rgb":

        data, layout = load_pixel_demos(files, n_obs_steps=cfg.n_obs_steps, chunk_size=cfg.chunk_size,
                                        num_demos=cfg.num_demos, gripper_index=facts["gripper_index"])
    else:
        data = load_demos(files, n_obs_steps=cfg.n_obs_steps, chunk_size=cfg.chunk_size, num_demos=cfg.num_demos,
                          is_grasped_index=facts["is_grasped_index"], gripper_index=facts["gripper_index"])
    torch.manual_seed(cfg.seed)
    model = _build(cfg, facts, data, layout)
    if cfg.init_encoder:
        init_image_encoder(model, cfg.init_encoder)
    if cfg.freeze_encoder:
        model.image_encoder.requires_grad_(False)
    params = _trainable(model, cfg.freeze_encoder)  # the same tensors for the whole run: built once, not per iteration
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=(0.95, 0.999), weight_decay=cfg.weight_decay)
    sched = get_cosine_schedule_with_warmup(opt, cfg.warmup_steps, cfg.iterations)
    ema = EMAModel(params, power=cfg.ema_power, use_ema_warmup=True)
    gen = torch.Generator().manual_seed(cfg.seed)
    state = {"iteration": 0, "history": [], "best": -1.0, "wall_s": 0.0}
    facts_now = {"policy_type": cfg.policy_type, "env_id": cfg.env_id, "control_mode": cfg.control_mode,
                 "action_dim": model.config.action_dim, "obs_dim": model.config.obs_dim,
                 "chunk_size": cfg.chunk_size, "n_obs_steps": cfg.n_obs_steps, "down_dims": list(cfg.down_dims)}
    if cfg.freeze_encoder:  # another parameter list for the optimiser and the EMA (absent: older runs resume)
        facts_now["freeze_encoder"] = True
    resumed = load_resume(out)
    if resumed is not None:
        ck, meta = resumed
        _check_resume_matches(meta, facts_now, out / RESUME_NAME)
        try:
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["opt"])
            sched.load_state_dict(ck["sched"])
            ema.load_state_dict(ck["ema"])
            gen.set_state(ck["gen"])
        except (RuntimeError, KeyError, ValueError) as e:
            raise ResumeError(f"{out / RESUME_NAME}: the saved state does not fit this model: "
                              f"{str(e).splitlines()[0]}") from None
        state = meta["state"]
        logger.info("resumed at iteration %d from %s", state["iteration"], out / RESUME_NAME)
    ema_model = _build(cfg, facts, data, layout)
    t0 = time.time() - state["wall_s"]
    bar = tqdm(range(state["iteration"], cfg.iterations), initial=state["iteration"], total=cfg.iterations,
               desc=f"train {cfg.env_id} {cfg.policy_type}")
    for it in bar:
        idx = torch.randint(0, len(data), (cfg.batch_size,), generator=gen)
        obs = data.obs[idx]
        if layout is not None and cfg.image_shift > 0:
            obs = random_shift(obs, layout, cfg.image_shift, gen)
        loss = model.compute_loss(obs, data.actions[idx], generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        ema.step(params)
        if it % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}", best=state["best"])
        done = it + 1
        if done % cfg.eval_every == 0 or done == cfg.iterations:
            ema_model.load_state_dict(model.state_dict())
            ema.copy_to(_trainable(ema_model, cfg.freeze_encoder))
            ema_model.eval()
            res = evaluate_policy(ema_model, eval_id, num_episodes=cfg.eval_episodes, seed=cfg.eval_seed,
                                  max_episode_steps=cfg.max_episode_steps)
            state["history"].append({"iteration": done, "success_rate": res["success_rate"],
                                     "loss": float(loss.item()), "wall_s": time.time() - t0})
            logger.info("iteration %d: success %.2f", done, res["success_rate"])
            if res["success_rate"] >= state["best"]:
                state["best"] = res["success_rate"]
                state["best_iteration"] = done
                ema_model.save_pretrained(out / "best")
            state["iteration"] = done
            state["wall_s"] = time.time() - t0
            save_resume(out, {"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                              "ema": ema.state_dict(), "gen": gen.get_state()},
                        {"iteration": done, "state": state, "model": facts_now})
    return _final_card(cfg, out, data.num_episodes, state)


def replan_seconds(policy, num_candidates: int = 40, reps: int = 5) -> float:
    """Median wall seconds of one replan's batched sample of ``num_candidates`` chunks (after one warm-up call).

    The observation is zeros of the policy's raw shape: sampling cost does not depend on its values.
    """
    cfg = policy.config
    obs = torch.zeros(1, cfg.n_obs_steps, cfg.obs_dim_raw)
    gen = torch.Generator().manual_seed(0)
    times = []
    with torch.no_grad():
        for i in range(reps + 1):
            t = time.perf_counter()
            policy.sample(obs, num_candidates, generator=gen)
            if i:
                times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def card_readme(card: dict) -> str:
    """The ``README.md`` of a checkpoint, from its ``card.json`` (written by eve-train and eve-train recard).

    An ``inference`` block (the sampler set after training) and a started image encoder get a line each.
    """
    t, ev = card["train_config"], card["eval"]
    k, n, seed = ev["successes"], ev["episodes"], ev["seed"]
    lo, hi = ev["wilson95"]
    lines = [f"# {card['policy_type']} policy for {card['env_id']} ({card['control_mode']})", "",
             f"- success: {k}/{n} = {k / n:.2f} (Wilson 95% [{lo:.2f}, {hi:.2f}]), seeds {seed}..{seed + n - 1}, "
             f"horizon {ev['max_episode_steps']} steps"]
    inf = card.get("inference")
    if inf:
        before, old = inf["before"], inf.get("eval_before") or {}
        lines.append(f"- inference: {inf['scheduler']}, {inf['num_inference_steps']} steps (trained with "
                     f"{before['scheduler']}, {before['num_inference_steps']} steps at its periodic evaluations"
                     + (f", then {old['successes']}/{old['episodes']} on these seeds"
                        if old.get("successes") is not None else "")
                     + f"); set by `{inf['command']}`")
    threads = card.get("torch_threads", t.get("num_threads"))
    lines.append(f"- trained: {card['iterations']} iterations (best at {card['best_iteration']}), batch "
                 f"{t['batch_size']}, {card['num_demos']} demos ({t['demos_dir']}), seed {card['seed']}, wall "
                 f"{card['wall_time_s'] / 60:.1f} min, {threads} torch thread(s) on a 2-core CPU machine")
    if t.get("init_encoder"):
        lines.append(f"- image encoder started from `{t['init_encoder']}`"
                     + (" and kept fixed (only the denoiser trained)" if t.get("freeze_encoder") else
                        ", then trained with the denoiser"))
    sampling_threads = (inf or {}).get("threads", threads)
    lines.append(f"- sampling: {card['replan_s_k40']:.3f} s per replan of 40 candidates (median of 5, "
                 f"{sampling_threads} thread(s))")
    lines.append(f"- command: `{card['command']}`")
    return "\n".join(lines) + "\n"


def card_training_facts(cfg: TrainConfig, num_demos: int, state: dict, policy, command: str) -> dict:
    """The training part of a checkpoint's ``card.json`` (eve-train's final card, and eve-train recard's for a run
    that stopped before it): the settings, the command, the demos, the history and wall time, the size, and the
    guidance scale the policy is steered at by default (its family's, ``GUIDANCE_SCALE_BY_FAMILY``)."""
    return {"env_id": cfg.env_id, "control_mode": cfg.control_mode, "policy_type": cfg.policy_type,
            "guidance_scale": GUIDANCE_SCALE_BY_FAMILY[cfg.policy_type], "command": command,
            "train_config": dataclasses.asdict(cfg), "seed": cfg.seed, "num_demos": num_demos,
            "iterations": cfg.iterations, "best_iteration": state.get("best_iteration"),
            "wall_time_s": round(state["wall_s"], 1), "history": state["history"],
            "num_params": sum(p.numel() for p in _trainable(policy)), "torch_threads": cfg.num_threads}


def card_eval(success_once: list[bool], lengths: list[int], seed: int, max_episode_steps: int) -> dict:
    """A card's ``eval`` block from an unsteered evaluation's per-episode outcomes (seeds ``seed``, ``seed + 1``...)."""

    k, n = sum(success_once), len(success_once)
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "seed": seed, "max_episode_steps": max_episode_steps, "successes": k,
            "success_rate": k / n, "wilson95": [lo, hi], "mean_length": sum(lengths) / n}


def _final_card(cfg: TrainConfig, out: Path, num_demos: int, state: dict) -> Path:
    best = out / "best"
    policy = load_policy(str(best))
    res = evaluate_policy(policy, eval_env_id(cfg), num_episodes=cfg.final_eval_episodes, seed=cfg.final_eval_seed,
                          max_episode_steps=cfg.max_episode_steps, progress=True)
    command = "eve-train " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    card = {**card_training_facts(cfg, num_demos, state, policy, command),
            "replan_s_k40": round(replan_seconds(policy), 4),
            "eval": card_eval(res["success_once"], res["lengths"], cfg.final_eval_seed, cfg.max_episode_steps)}
    card["weights_sha256"] = weights_sha256(best)  # load_policy verifies the weights against it
    k, n = card["eval"]["successes"], card["eval"]["episodes"]
    (best / "card.json").write_text(json.dumps(card, indent=2))
    (best / "README.md").write_text(card_readme(card))
    logger.info("final: %d/%d success", k, n)
    return best
