"""Committed runs replay: every folder under docs/results/replay/ reruns from its manifest's command and gives
the same records, episode by episode (outcome, length, label, events, triggers, verifier calls, returns and STAC
scores), unsteered and steered, for the diffusion, flow and pixel policies.

The folders are made by scripts/make_replay_records.sh under the pinned CPU numerics (eve_gym/numerics.py), so
they hold on any x86 CPU with AVX2 (docs/claims.md); the larger published folders predate the pin.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from eve_gym.runs import RunDirectory, without_timings

ROOT = Path(__file__).resolve().parents[1]
REPLAY = ROOT / "docs" / "results" / "replay"
FOLDERS = sorted(p.name for p in REPLAY.iterdir() if (p / "manifest.json").is_file())


def _key(r: dict) -> tuple:
    return r["task"], r["arm"], r["episode_id"]


def _strip(r: dict) -> dict:
    return without_timings(r)  # the fields that are not a function of the inputs


def test_the_replay_folders_cover_steered_arms_of_three_policy_kinds():
    assert FOLDERS == ["PickCube-v1_diffusion", "PushCube-v1_qpos0.1_flow", "PutCubeOnPlatePixels-v1_light0.5"]
    for name in FOLDERS:
        manifest = json.loads((REPLAY / name / "manifest.json").read_text())
        assert manifest["numerics"]["pinned"], name  # made under the pin
        recs = RunDirectory(REPLAY / name).read_records()
        assert any(r["verifier_calls"] > 0 for r in recs) and any(r["arm"] == "base" for r in recs), name


def _replay_argv(argv: list[str], out: Path) -> list[str]:
    args = list(argv[1:])  # argv[0] is "eve-eval"
    i = args.index("--out")
    args[i + 1] = str(out)
    return args


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("name", FOLDERS)
def test_committed_records_replay_from_their_command(tmp_path, name):
    from eve_gym.cli import eval as cli

    folder = REPLAY / name
    manifest = json.loads((folder / "manifest.json").read_text())
    want = {_key(r): _strip(r) for r in RunDirectory(folder).read_records()}
    cli.main(_replay_argv(manifest["argv"], tmp_path / "run"))
    got = {_key(r): _strip(r) for r in RunDirectory(tmp_path / "run").read_records()}
    assert sorted(got) == sorted(want)
    for key in sorted(want):
        assert got[key] == want[key], key
