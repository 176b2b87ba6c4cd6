"""``eve-train recard``: re-evaluate a trained checkpoint with other inference settings and rewrite its card.

    eve-train recard outputs/train/PutCubeOnPlate-v1-pixel-diffusion-b/best \\
        --scheduler ddpm --num-inference-steps 100 --workers 2

The sampler is part of a policy's config (``config.json``: ``scheduler``, ``num_inference_steps``), not of its
weights, and ``eve-train`` evaluates with the one it was trained with. This sets them in the checkpoint's
``config.json``, runs the card's evaluation again (the same held-out seeds, horizon and unsteered protocol as
``eve-train``'s final evaluation, :func:`eve_gym.training.rollout.evaluate_policy`; ``--workers`` split the seeds
into contiguous blocks, one process each), re-measures ``replan_s_k40``, and rewrites ``card.json`` and
``README.md``: the training facts are kept, ``eval`` is replaced, and ``inference`` records the settings, the
evaluation the card had before and this command. Choose the settings on other seeds than the card's (eve-train's
periodic seeds, 10000..), so that the card's seeds stay held out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import shutil
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

from eve_gym.policies.factory import load_policy
from eve_gym.training.config import TrainConfig, eval_env_id
from eve_gym.training.demos import demo_files
from eve_gym.training.rollout import evaluate_policy
from eve_gym.training.train import card_eval, card_readme, card_training_facts, load_resume, replan_seconds

__all__ = ["main"]


def _evaluate(folder: str, env_id: str, seed: int, episodes: int, horizon: int) -> dict:
    torch.set_num_threads(1)

    return evaluate_policy(load_policy(folder), env_id, num_episodes=episodes, seed=seed, max_episode_steps=horizon)


def _card_from_training(best: Path) -> dict:
    """The training facts of a card, for a ``best/`` whose eve-train run stopped before its final evaluation.

    From the run folder (``best/..``): ``train_config.json``, the resume state's history and wall time
    (``resume.json``, :func:`eve_gym.training.train.load_resume`) and the demos it trained on. ``eval`` holds no
    result (``successes`` None) until this command's evaluation replaces it.
    """

    from eve_gym.training.dataset import successful_episodes  # noqa: PLC0415  optional extra: demos (h5py)

    run = best.parent
    if not (run / "train_config.json").is_file():
        raise SystemExit(f"{best} has no card.json and {run} no train_config.json: not an eve-train best/ folder")
    cfg = TrainConfig(**json.loads((run / "train_config.json").read_text()))
    resumed = load_resume(run)
    if resumed is None:
        raise SystemExit(f"{run} has no resume state to take the training facts from")
    state = resumed[1]["state"]
    files = demo_files(cfg.demos_dir, cfg.env_id, cfg.control_mode, obs_mode=cfg.obs_mode)
    num_demos = sum(1 for _ in successful_episodes(files, cfg.num_demos))
    argv = []
    for k, v in dataclasses.asdict(cfg).items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            argv.append(flag if v else "--no-" + k.replace("_", "-"))
        else:
            argv.append(f"{flag} " + (" ".join(map(str, v)) if isinstance(v, list) else str(v)))
    card = card_training_facts(cfg, num_demos, state, load_policy(str(best)), "eve-train " + " ".join(argv))
    card["eval"] = {
        "episodes": cfg.final_eval_episodes,
        "seed": cfg.final_eval_seed,
        "max_episode_steps": cfg.max_episode_steps,
        "successes": None,
        "note": "eve-train stopped before its final evaluation",
    }
    return card


def _evaluate_blocks(folder: str, env_id: str, seed0: int, n: int, horizon: int, workers: int) -> tuple[list, list]:
    """Episodes seed0 .. seed0 + n - 1 in ``workers`` contiguous blocks, one process each: (successes, lengths)."""
    w = max(1, min(workers, n))
    blocks = [(seed0 + i * n // w, (i + 1) * n // w - i * n // w) for i in range(w)]
    with ProcessPoolExecutor(w) as pool:
        results = list(
            pool.map(
                _evaluate, [folder] * w, [env_id] * w, [s for s, _ in blocks], [e for _, e in blocks], [horizon] * w
            )
        )
    return [s for r in results for s in r["success_once"]], [x for r in results for x in r["lengths"]]


def _probe(folder: Path, config: dict, card: dict, seed0: int, n: int, workers: int) -> dict:
    """Evaluates ``config`` on a temporary copy of the checkpoint; prints and returns the outcomes."""

    env_id = eval_env_id(TrainConfig(**card["train_config"]))
    with tempfile.TemporaryDirectory() as tmp:
        for f in folder.iterdir():
            if f.is_file() and f.name not in ("config.json", "card.json", "README.md"):
                shutil.copy(f, tmp)
        Path(tmp, "config.json").write_text(json.dumps(config, indent=2))
        success, lengths = _evaluate_blocks(tmp, env_id, seed0, n, card["eval"]["max_episode_steps"], workers)
    out = {
        "checkpoint": str(folder),
        "scheduler": config.get("scheduler"),
        "num_inference_steps": config.get("num_inference_steps"),
        "seeds": [seed0, seed0 + n - 1],
        "successes": sum(success),
        "episodes": n,
        "success_once": success,
        "lengths": lengths,
    }
    print(json.dumps(out))
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="eve-train recard", description=__doc__.splitlines()[0].split(": ", 1)[1])
    p.add_argument("checkpoint", help="a checkpoint folder with config.json and card.json (eve-train's best/)")
    p.add_argument("--scheduler", choices=("ddim", "ddpm"), default=None, help="diffusion sampler at inference")
    p.add_argument("--num-inference-steps", type=int, default=None)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument(
        "--probe",
        type=int,
        nargs=2,
        metavar=("SEED", "EPISODES"),
        default=None,
        help="only evaluate these settings on EPISODES episodes from SEED (pick them on seeds other than "
        "the card's) and print the outcomes; the checkpoint and its card are left as they are",
    )
    a = p.parse_args(argv)

    torch.set_num_threads(1)

    folder = Path(a.checkpoint)
    card_path, config_path = folder / "card.json", folder / "config.json"
    config = json.loads(config_path.read_text())
    card = json.loads(card_path.read_text()) if card_path.is_file() else _card_from_training(folder)
    if a.scheduler is not None and config.get("policy_type") != "diffusion":
        raise SystemExit(f"--scheduler applies to diffusion policies; {folder} is {config.get('policy_type')}")
    before = {k: config.get(k) for k in ("scheduler", "num_inference_steps")}
    if a.scheduler is not None:
        config["scheduler"] = a.scheduler
    if a.num_inference_steps is not None:
        if a.num_inference_steps < 1:
            raise SystemExit("--num-inference-steps must be >= 1")
        config["num_inference_steps"] = a.num_inference_steps
    if a.probe is not None:
        return _probe(folder, config, card, *a.probe, a.workers)
    config_path.write_text(json.dumps(config, indent=2))
    load_policy(str(folder))  # the new config must load before any episode runs

    old = card["eval"]
    n, seed0, horizon = old["episodes"], old["seed"], old["max_episode_steps"]
    env_id = eval_env_id(TrainConfig(**card["train_config"]))
    success, lengths = _evaluate_blocks(str(folder), env_id, seed0, n, horizon, a.workers)
    args = argv if argv is not None else sys.argv[1:]
    command = "eve-train recard " + " ".join(shlex.quote(x) for x in args)
    card["inference"] = {
        "scheduler": config.get("scheduler"),
        "num_inference_steps": config.get("num_inference_steps"),
        "before": before,
        "eval_before": old,
        "command": command,
        "threads": 1,
    }
    card["eval"] = card_eval(success, lengths, seed0, horizon)
    card["replan_s_k40"] = round(replan_seconds(load_policy(str(folder))), 4)
    card_path.write_text(json.dumps(card, indent=2))
    (folder / "README.md").write_text(card_readme(card))
    inf = card["inference"]
    print(
        json.dumps(
            {
                "checkpoint": str(folder),
                "eval": card["eval"],
                "inference": inf["scheduler"],
                "steps": inf["num_inference_steps"],
                "replan_s_k40": card["replan_s_k40"],
            },
            indent=1,
        )
    )
    return card
