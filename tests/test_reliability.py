"""Reliability of eve-eval: bad input fails fast with one line, every documented command line parses."""
from __future__ import annotations

import argparse
import json
import re
import runpy
import shlex
import sys
from pathlib import Path

import pytest

from eve_gym.cli import eval as cli
from eve_gym.eval.config import ArmConfig, EvalConfig
from eve_gym.eval.preflight import ConfigError, preflight
from eve_gym.runs import read_text
from eve_gym.testing import ScriptedVLMServer

ROOT = Path(__file__).resolve().parents[1]


def _fails(argv: list[str], capsys, monkeypatch) -> str:
    """Runs eve-eval in-process; asserts exit 2 with one line and no env built; returns that line."""
    from eve_gym.eval import worker  # the worker builds each (task, arm) runtime

    def no_env(*a, **k):
        raise AssertionError("an env was built despite bad input")

    monkeypatch.setattr(worker, "ArmRuntime", no_env)
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2, exc.value.code
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("eve-eval: error: "), err
    assert "Traceback" not in "\n".join(err)
    return err[-1]


@pytest.mark.parametrize("argv, field, value", [
    (["--tasks", "NoSuchTask-v1", "--arms", "base", "--episodes", "1"], "--tasks", "NoSuchTask-v1"),
    (["--tasks", "PickCube-v1@qpos-0.5", "--arms", "base"], "--tasks", "qpos-0.5"),
    (["--tasks", "PickCube-v1@warp9", "--arms", "base"], "--tasks", "warp9"),
    (["--arms", "base", "nosucharm"], "--arms", "nosucharm"),
    (["--episodes", "-3"], "--episodes", "-3"),
    (["--episodes", "0"], "--episodes", "0"),
    (["--workers", "0"], "--workers", "0"),
    (["--num-candidates", "0"], "--num-candidates", "0"),
    (["--image-size", "500"], "image_size", "500"),
    (["--sensor-size", "0"], "--sensor-size", "0"),
    (["--preset", "nosuchpreset"], "--preset", "nosuchpreset"),
    (["--tasks", "PickCube-v1", "--arms", "base", "--policy", "no/such/checkpoint"], "--policy", "no/such/checkpoint"),
    # a policy whose config.json is for another observation size (trained on PushCube-v1)
    (["--tasks", "PickCube-v1", "--arms", "base", "--policy", "PushCube-v1-diffusion"], "--policy",
     "observation dim 35 (the task gives 42)"),
    # a threshold file made for another K (the shipped calibration is K = 40; alg1 uses STAC)
    (["--tasks", "PickCube-v1", "--arms", "base", "alg1", "--num-candidates", "8"], "--num-candidates", "K=40"),
])
def test_bad_input_is_one_line_and_exit_2_before_any_env(argv, field, value, tmp_path, capsys, monkeypatch):
    line = _fails([*argv, "--out", str(tmp_path / "run")], capsys, monkeypatch)
    assert field in line and value in line, line
    assert not (tmp_path / "run" / "episodes.jsonl").exists()


def test_weights_that_do_not_match_the_verifiers_are_refused():
    with pytest.raises(ValueError, match=r"weights.*zero weight.*\('pivot',\)"):
        ArmConfig("p", verifiers=("pivot",), weights=(0.0, 1.0))
    with pytest.raises(ValueError, match="weights"):
        ArmConfig("p", verifiers=("pivot", "primitive"), weights=(float("nan"), 1.0))


def test_arm_weights_are_a_mapping_by_verifier_kind_and_a_pair_is_converted():
    from eve_gym.eval.build import arm_verifiers
    from eve_gym.tasks import TASKS

    arm = ArmConfig("m", verifiers=("pivot", "primitive"), weights={"pivot": 0.25, "primitive": 0.75})
    assert arm.weights == {"pivot": 0.25, "primitive": 0.75}
    assert ArmConfig("p", verifiers=("pivot", "primitive"), weights=(0.25, 0.75)).weights == arm.weights
    with pytest.raises(ValueError, match=r"`weights` .* has no entry for \['primitive'\]"):
        ArmConfig("q", verifiers=("pivot", "primitive"), weights={"pivot": 1.0})
    _, weights = arm_verifiers(arm, EvalConfig(tasks=("PickCube-v1",), arms=(arm,)), TASKS["PickCube-v1"], 0)
    assert weights == {"oracle-pivot": 0.25, "oracle-primitive": 0.75}


def test_the_primitive_nudge_length_reaches_both_primitive_verifiers():
    from eve_gym.eval.build import arm_verifiers
    from eve_gym.eval.config import VerifierBackendConfig
    from eve_gym.tasks import TASKS

    arm = ArmConfig("m", verifiers=("primitive",), weights=(0.0, 1.0), primitive_magnitude_m=0.025)
    for backend in ("oracle", "vlm"):
        cfg = EvalConfig(tasks=("PickCube-v1",), arms=(arm,), verifier=VerifierBackendConfig(backend=backend))
        (v,), _ = arm_verifiers(arm, cfg, TASKS["PickCube-v1"], 0)
        assert v.magnitude_m == 0.025, backend
    with pytest.raises(ValueError, match="`primitive_magnitude_m` must be > 0"):
        ArmConfig("m", verifiers=("primitive",), weights=(0.0, 1.0), primitive_magnitude_m=0.0)


@pytest.mark.parametrize("field", ["min_gap", "hold"])
@pytest.mark.parametrize("value", [-1, 1.5, True])
def test_a_bad_hold_or_min_gap_is_refused(field, value):
    with pytest.raises(ValueError, match=rf"arm 'h': `{field}` must be an int >= 0, got {value!r}"):
        ArmConfig("h", verifiers=("pivot",), weights=(1.0, 0.0), **{field: value})


@pytest.mark.parametrize(("kwargs", "match"), [({"hold": 0, "hold_extend": True}, "it needs `hold` >= 1"),
                                               ({"hold": 2, "hold_extend": 1}, "`hold_extend` must be a bool")])
def test_an_extended_hold_without_a_hold_or_a_bool_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ArmConfig("h", verifiers=("pivot",), weights=(1.0, 0.0), **kwargs)


def _policy_copy(tmp_path: Path, **calibration) -> Path:
    import shutil

    from eve_gym.policies.factory import CHECKPOINT_DIR

    dst = tmp_path / "PickCube-v1-diffusion-copy"
    shutil.copytree(CHECKPOINT_DIR / "PickCube-v1-diffusion", dst)
    cal = json.loads((dst / "calibration.json").read_text())
    cal.update(calibration)
    (dst / "calibration.json").write_text(json.dumps(cal))
    return dst


@pytest.mark.parametrize("calibration, match", [
    ({"policy": "PushCube-v1-diffusion"}, "made for policy 'PushCube-v1-diffusion'"),
    ({"task": "PushCube-v1"}, "calibrated on 'PushCube-v1'"),
    ({"num_candidates": 16}, "K=16"),
])
def test_a_threshold_file_for_another_policy_or_k_is_refused(tmp_path, calibration, match):
    from eve_gym.eval.presets import ARMS

    policy = _policy_copy(tmp_path, **calibration)
    if "policy" not in calibration:  # the copy is named differently: record its own name
        cal = json.loads((policy / "calibration.json").read_text())
        cal["policy"] = policy.name
        (policy / "calibration.json").write_text(json.dumps(cal))
    cfg = EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["base"], ARMS["alg1"]), policy=str(policy),
                     episodes=1, out=str(tmp_path / "out"))
    with pytest.raises(ConfigError, match=match):
        preflight(cfg, check_network=False)
    preflight(EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["base"], ARMS["alg1"]), policy=str(policy),
                         episodes=1, stac_threshold=0.05, out=str(tmp_path / "out")), check_network=False)


def test_output_folder_with_results_is_refused_unless_resume_or_overwrite(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    (out / "episodes.jsonl").write_text("")
    (out / "manifest.json").write_text("{}")
    line = _fails(["--preset", "smoke", "--out", str(out)], capsys, monkeypatch)
    assert "--out" in line and "already holds results" in line and "--resume" in line and "--overwrite" in line
    base = dict(tasks=("PickCube-v1",), arms=(ArmConfig("base", triggers=("never",)),), episodes=1, out=str(out))
    preflight(EvalConfig(**base, resume=True), check_network=False, load_policies=False)
    assert (out / "episodes.jsonl").exists()
    with pytest.raises(ConfigError, match="--policy"):  # refused for another reason: nothing is deleted
        preflight(EvalConfig(**base, overwrite=True, policy="no/such/policy"), check_network=False)
    assert (out / "episodes.jsonl").exists()
    preflight(EvalConfig(**base, overwrite=True), check_network=False, load_policies=False)
    assert not (out / "episodes.jsonl").exists() and not (out / "manifest.json").exists()
    with pytest.raises(ValueError, match="resume.*overwrite"):
        EvalConfig(**base, resume=True, overwrite=True)


@pytest.mark.vlm
def test_vlm_endpoint_is_checked_up_front(tmp_path, capsys, monkeypatch):
    with ScriptedVLMServer(model="served-model") as server:
        url = server.base_url
        line = _fails(["--preset", "smoke", "--verifiers", "vlm", "--vlm-base-url", url, "--vlm-model", "other",
                       "--out", str(tmp_path / "a")], capsys, monkeypatch)
        assert "--vlm-model 'other'" in line and "served-model" in line
        ok = EvalConfig(tasks=("PickCube-v1",), arms=(ArmConfig("e", verifiers=("pivot",), weights=(1, 0)),),
                        episodes=1, out=str(tmp_path / "b"))
        import dataclasses

        from eve_gym.eval.preflight import check_vlm

        check_vlm(dataclasses.replace(ok, verifier=dataclasses.replace(
            ok.verifier, backend="vlm", vlm_base_url=(url,), vlm_model="served-model")))
    # the server is gone: nothing listens on that port any more
    line = _fails(["--preset", "smoke", "--verifiers", "vlm", "--vlm-base-url", url, "--vlm-model", "served-model",
                   "--out", str(tmp_path / "c")], capsys, monkeypatch)
    assert f"--vlm-base-url {url}" in line and "unreachable" in line


def test_an_arm_whose_every_episode_errored_exits_non_zero(tmp_path, capsys, monkeypatch):
    """Env faults: a crashing env is recorded per episode, counted under errors (not in k/n), exit 1."""
    from eve_gym.eval import worker  # the worker builds each (task, arm) runtime

    class Broken:
        def __init__(self, *a, **k):
            raise RuntimeError("the simulator is on fire")

    monkeypatch.setattr(worker, "ArmRuntime", Broken)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        cli.main(["--preset", "smoke", "--arms", "base", "--episodes", "3", "--out", str(out)])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "every episode of arm 'base'" in err and "the simulator is on fire" in err
    summary = json.loads((out / "summary.json").read_text())
    s = summary["per_task"]["PickCube-v1@qpos0.2"]["base"]["success"]
    assert (s["k"], s["n"], s["errors"]) == (0, 0, 3)
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 3


def test_a_run_whose_envs_keep_failing_stops(tmp_path, capsys, monkeypatch):
    from eve_gym.eval import worker  # the worker builds each (task, arm) runtime

    class Broken:
        def __init__(self, *a, **k):
            raise RuntimeError("no rendering device")

    monkeypatch.setattr(worker, "ArmRuntime", Broken)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        cli.main(["--preset", "smoke", "--arms", "base", "--episodes", "50", "--max-consecutive-errors", "4",
                  "--out", str(out)])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "stopped after 4 failed episodes in a row" in err and "no rendering device" in err
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 4


def test_error_episodes_are_not_failures_in_k_of_n():
    from eve_gym.reporting.report import format_table, summarize
    from eve_gym.runs import make_record

    recs = [make_record(arm=a, task="T", episode_id=i, seed=i, success_once=ok, error=err)
            for a in ("base", "eve") for i, (ok, err) in enumerate([(True, None), (False, None), (False, "boom")])]
    s = summarize(recs)
    eve = s["per_task"]["T"]["eve"]
    assert (eve["success"]["k"], eve["success"]["n"], eve["success"]["errors"]) == (1, 2, 1)
    assert eve["paired"]["n_pairs"] == 2 and eve["first_error"] == "boom"
    assert "1/2 (+1 errored)" in format_table(s)


# ------------------------------------------------------------------ every documented command parses
_PROGRAMS = ("eve-", "make ", "python ")


def _doc_commands() -> list[tuple[str, str]]:
    cmds = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = doc.read_text(encoding="utf-8")
        for block in re.findall(r"```(?:bash|sh|console)\n(.*?)```", text, flags=re.S):
            joined = re.sub(r"\\\n\s*", " ", block)
            for line in joined.splitlines():
                line = line.split("  #")[0].split(" # ")[0].strip()
                if line.startswith(_PROGRAMS):
                    cmds.append((f"{doc.name}: {line[:60]}", line))
    return cmds


class _Parsed(Exception):
    """Raised right after a command line was parsed, so no work runs."""


def _entry(prog: str):
    import configparser

    cfgp = configparser.ConfigParser()
    cfgp.read(ROOT / "setup.cfg")
    scripts = dict(line.split(" = ") for line in cfgp["options.entry_points"]["console_scripts"].strip().splitlines())
    assert prog in scripts, f"{prog} is not a console script in setup.cfg"
    module, func = scripts[prog].split(":")
    import importlib

    return getattr(importlib.import_module(module), func)


def _parse_only(monkeypatch, seen: list) -> None:
    import tyro

    real_tyro, real_parse = tyro.cli, argparse.ArgumentParser.parse_args

    def tyro_cli(cls, *a, **k):
        value = real_tyro(cls, *a, **k)
        seen.append(value)
        if isinstance(value, cli.EvalArgs):  # eve-eval: also resolve the preset and its static checks
            from eve_gym.eval.preflight import check_tasks

            check_tasks(cli.resolve(value))
        raise _Parsed

    def parse_args(self, *a, **k):
        ns = real_parse(self, *a, **k)
        seen.append(ns)
        raise _Parsed

    monkeypatch.setattr(tyro, "cli", tyro_cli)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_args)


def test_the_docs_show_commands():
    cmds = _doc_commands()
    assert sum(c.startswith("eve-eval") for _, c in cmds) >= 5, cmds


@pytest.mark.parametrize("line", [c for _, c in _doc_commands()], ids=[i for i, _ in _doc_commands()])
def test_every_documented_command_line_parses(line, monkeypatch):
    words = shlex.split(line)
    if words[0] == "make":
        targets = re.findall(r"^([A-Za-z_-]+):", (ROOT / "Makefile").read_text(), flags=re.M)
        assert all(w in targets for w in words[1:] if not w.startswith("-")), (words, targets)
        return
    if words[0] == "python" and words[1:2] == ["-m"] or words[0] in ("pip", "vllm"):
        pytest.skip("not an eve_gym command")
    seen: list = []
    _parse_only(monkeypatch, seen)
    with pytest.raises(_Parsed):
        if words[0] == "python":
            script = ROOT / words[1]
            assert script.is_file(), script
            monkeypatch.setattr(sys, "argv", [str(script), *words[2:]])
            runpy.run_path(str(script), run_name="__main__")
        else:
            _entry(words[0])(words[1:])
    assert seen


def test_help_examples_use_real_flags(monkeypatch):
    """The examples in `eve-eval --help` (the module docstring) parse with the real parser."""
    lines = [x.strip().split("  #")[0] for x in cli.__doc__.splitlines() if x.strip().startswith("eve-eval ")]
    assert len(lines) >= 5
    seen: list = []
    _parse_only(monkeypatch, seen)
    for line in lines:
        seen.clear()
        with pytest.raises(_Parsed):
            cli.main(shlex.split(line)[1:])
        assert seen, line


# ------------------------------------------------------------------ strict JSON, no machine paths
def _strict_load(text: str):
    def no_constant(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=no_constant)


_ABSOLUTE = re.compile(r'"(/(?:work|home|tmp|root|Users|private|var|opt)/[^"]*)"')


def test_shipped_json_files_are_strict_and_hold_no_absolute_paths():
    files = [*sorted((ROOT / "eve_gym" / "checkpoints").rglob("*.json")),
             *sorted((ROOT / "docs" / "results").rglob("*.json"))]
    assert any(f.name == "calibration.json" for f in files)
    for f in files:
        text = f.read_text(encoding="utf-8")
        _strict_load(text)
        assert not _ABSOLUTE.search(text), f"{f.relative_to(ROOT)} records {_ABSOLUTE.search(text).group(1)}"
    results = ROOT / "docs" / "results"
    for f in sorted([*results.rglob("*.jsonl"), *results.rglob("*.jsonl.gz")]):  # records, committed compressed
        for line in read_text(f).splitlines():
            _strict_load(line)


def test_summary_json_is_strict_json(tmp_path):
    from eve_gym.reporting.report import write_report
    from eve_gym.runs import RunDirectory, make_record

    run = RunDirectory(tmp_path)
    run.write_manifest({"seeds": [0]})
    run.append(make_record(arm="base", task="T", episode_id=0, seed=0))  # stac scores NaN, AUROC undefined
    write_report(tmp_path)
    summary = _strict_load((tmp_path / "summary.json").read_text())
    assert summary["per_task"]["T"]["base"]["trigger_quality"]["auroc_stac_max"] is None
    assert "NaN" not in (tmp_path / "episodes.jsonl").read_text()


# ------------------------------------------------------------------ env faults inside an episode
@pytest.mark.sim
@pytest.mark.slow
def test_an_exception_inside_an_episode_is_recorded_and_the_run_continues(tmp_path, monkeypatch):
    import dataclasses

    from eve_gym.eval.presets import ARMS
    from eve_gym.wrappers import chunk_execution

    real, calls = chunk_execution.ChunkExecution.step, []

    def flaky(self, action):
        calls.append(1)
        if len(calls) == 3:  # mid-way through the first episode
            raise RuntimeError("PhysX lost the cube")
        return real(self, action)

    monkeypatch.setattr(chunk_execution.ChunkExecution, "step", flaky)
    cfg = EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["base"],), episodes=2, num_candidates=4,
                     out=str(tmp_path / "run"))
    summary = cli.run_eval(dataclasses.replace(cfg), argv=["test"], progress=False)
    recs = {r["episode_id"]: r for r in map(json.loads, (tmp_path / "run" / "episodes.jsonl").read_text().splitlines())}
    assert "PhysX lost the cube" in recs[0]["error"] and recs[1]["error"] is None and recs[1]["length"] > 0
    s = summary["per_task"]["PickCube-v1"]["base"]["success"]
    assert (s["n"], s["errors"]) == (1, 1)


# ------------------------------------------------------------------ checkpoints
@pytest.mark.parametrize("damage, match", [
    ("no_weights", r"is missing model\.safetensors"),
    ("no_config", r"is missing config\.json"),
    ("truncated", r"model\.safetensors is unreadable"),
    ("action_dim", r"model\.safetensors does not match config\.json.*shape mismatch"),
    ("obs_dim", r"model\.safetensors does not match config\.json.*shape mismatch"),
])
def test_a_damaged_checkpoint_is_a_clear_error_naming_the_file(tmp_path, damage, match, capsys, monkeypatch):
    import shutil

    from eve_gym.policies.factory import CHECKPOINT_DIR, load_policy
    from eve_gym.policies.modeling import CheckpointError

    ck = tmp_path / "ck"
    shutil.copytree(CHECKPOINT_DIR / "PickCube-v1-diffusion", ck)
    cfg = json.loads((ck / "config.json").read_text())
    if damage == "no_weights":
        (ck / "model.safetensors").unlink()
    elif damage == "no_config":
        (ck / "config.json").unlink()
    elif damage == "truncated":
        data = (ck / "model.safetensors").read_bytes()
        (ck / "model.safetensors").write_bytes(data[: len(data) // 2])
    elif damage == "action_dim":  # a config for another action dimension
        cfg.update(action_dim=7, action_low=[-1.0] * 7, action_high=[1.0] * 7)
    else:  # ... or another observation dimension
        cfg["obs_keep"] = cfg["obs_keep"][:-3]
    if damage in ("action_dim", "obs_dim"):
        (ck / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=match) as exc:
        load_policy(str(ck))
    assert str(ck) in str(exc.value)
    # and eve-eval says so in one line before any env
    line = _fails(["--tasks", "PickCube-v1", "--arms", "base", "--policy", str(ck), "--out", str(tmp_path / "o")],
                  capsys, monkeypatch)
    assert "--policy" in line and str(ck) in line


def _reliability_test_refs() -> list[tuple[str, str | None]]:
    """(test file, test name or None) for every test the reliability table (docs/reliability.md) names."""
    section = (ROOT / "docs" / "reliability.md").read_text(encoding="utf-8")
    refs = []
    for row in (line for line in section.splitlines() if line.startswith("| ") and "`" in line):
        current = None
        for token in re.findall(r"`([^`]+)`", row.rsplit(" | ", 1)[-1]):
            if token.startswith("tests/"):
                current, _, name = token.partition("::")
                refs.append((current, name or None))
            elif token.startswith("::") and current is not None:
                refs.append((current, token[2:]))
    return refs


def test_every_test_the_reliability_table_names_exists():
    refs = _reliability_test_refs()
    assert len(refs) >= 25, refs
    missing = [f"{f}::{n}" if n else f for f, n in refs
               if not (ROOT / f).is_file() or (n and f"def {n}(" not in (ROOT / f).read_text(encoding="utf-8"))]
    assert not missing, f"docs/reliability.md names tests that do not exist: {missing}"


def test_every_protection_check_edits_the_source_it_names_and_runs_real_tests():
    """scripts/check_protections.py removes each protection by an exact edit: it must not go stale."""
    mod = runpy.run_path(str(ROOT / "scripts" / "check_protections.py"))
    mutations = mod["MUTATIONS"]
    assert len({m.id for m in mutations}) == len(mutations) >= 25
    for m in mutations:
        assert (ROOT / m.file).read_text(encoding="utf-8").count(m.old) == 1, (m.id, m.file)
        for t in m.tests:
            path, _, name = t.partition("::")
            assert (ROOT / path).is_file() and (not name or f"def {name}(" in (ROOT / path).read_text()), (m.id, t)


# ------------------------------------------------------------------ every relative link in the docs resolves
_LINK = re.compile(r"\]\(([^)\s]+)\)")


def test_every_relative_link_of_the_readme_and_docs_resolves():
    """README.md, docs/*.md and benchmarks/README.md: each relative link names a file or folder that exists
    (the README is the short product page; what left it lives in docs/, linked from it)."""
    docs = [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken, n = [], 0
    for doc in docs:
        for target in _LINK.findall(doc.read_text(encoding="utf-8")):
            if target.startswith(("http://", "https://", "mailto:", "#")):
                continue
            n += 1
            path = target.split("#", 1)[0]
            if not (doc.parent / path).exists():
                broken.append(f"{doc.relative_to(ROOT)} -> {target}")
    assert n > 50 and not broken, broken


def test_the_soak_row_of_docs_reliability_quotes_the_committed_soak_run():
    """docs/reliability.md's soak figures are those of benchmarks/soak.json (the run's output, command and machine)."""
    soak = json.loads((ROOT / "benchmarks" / "soak.json").read_text())
    lines = (ROOT / "docs" / "reliability.md").read_text().splitlines()
    row = next(line for line in lines if line.startswith("| Soak"))
    g = soak["growth"]
    assert f"{soak['episodes']:,} episodes, {len(soak['kills'])} kills: {soak['records']:,} records" in row
    assert f"{soak['errors_from_kills']} of them the killed episodes' error records" in row
    assert f"worker RSS {g['worker_rss_growth']:+.2%} from episode {g['from_episode']} to {g['to_episode']:,}" in row
    assert f"descriptors {g['worker_fds_max'][0]} then {g['worker_fds_max'][1]}" in row
