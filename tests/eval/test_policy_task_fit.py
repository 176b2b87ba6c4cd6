"""A policy that cannot observe what the task gives is refused before any episode (one line, exit 2)."""

from __future__ import annotations

import pytest

from eve_gym.cli import eval as cli
from eve_gym.eval import preflight
from eve_gym.tasks import adapters


@pytest.mark.parametrize("name", ["PutCubeOnPlate-v1-pixel-flow", "PutCubeOnPlate-v1-pixel-diffusion"])
def test_a_pixel_policy_on_the_state_task_its_card_names_is_refused_naming_the_pixel_task(
    name, tmp_path, capsys, monkeypatch
):
    monkeypatch.setattr(adapters, "make_task_env", lambda *a, **k: pytest.fail("an env was built"))
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as exc:
        cli.main(["--tasks", "PutCubeOnPlate-v1@distract4", "--policy", name, "--arms", "base", "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "observes flat pixels" in err[0] and "12313 entries" in err[0]
    assert "'PutCubeOnPlatePixels-v1@distract4'" in err[0]  # the task to run it on, shift kept
    assert not out.exists()  # nothing written


def test_a_pixel_policy_on_its_pixel_task_passes(tmp_path):
    cfg = cli.resolve(
        cli.EvalArgs(
            tasks=("PutCubeOnPlatePixels-v1",),
            policy="PutCubeOnPlate-v1-pixel-flow",
            arms=("base",),
            out=str(tmp_path / "o"),
        )
    )
    preflight.preflight(cfg, check_network=False)
