"""Every named preset resolves: its tasks parse (task and shift), its arms are valid, its budget is set."""
from __future__ import annotations

import pytest

from eve_gym.eval.presets import ARMS, PRESETS, get_preset
from eve_gym.tasks import get_task


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_tasks_and_arms_resolve(name):
    cfg = get_preset(name)
    assert cfg.tasks and cfg.arms and cfg.episodes >= 1
    for t in cfg.tasks:
        task, _ = get_task(t)  # raises on an unknown task or shift token
        assert task.horizon > 0
    names = [a.name for a in cfg.arms]
    assert len(set(names)) == len(names), f"{name}: duplicate arm names {names}"
    assert names[0] == "base", f"{name}: the paired reference must come first"
    for a in cfg.arms:
        assert a.name in ARMS and ARMS[a.name] == a, f"{name}: arm {a.name!r} differs from ARMS[{a.name!r}]"


# the small presets: make demo, the CI smoke run, and the per-level sweeps (base only / base + ceiling)
SMALL = {"demo", "smoke", "shifts", "ceilings"}


def test_paired_presets_meet_the_75_episode_minimum():
    short = {name: cfg.episodes for name, cfg in PRESETS.items() if name not in SMALL and cfg.episodes < 75}
    assert not short, f"paired presets below SimplerEnv's 75-episode minimum: {short}"


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(KeyError, match="table1"):
        get_preset("tabel1")


def test_frontier_preset_has_the_controls_and_the_budget_sweeps():
    cfg = get_preset("frontier")
    names = [a.name for a in cfg.arms]
    assert cfg.tasks == ("PickCube-v1@qpos0.1", "PushCube-v1@qpos0.1") and cfg.episodes == 100 and cfg.workers == 2
    for n in ("base", "always", "alg1", "cumulative_thr0.25", "random0.2", "random0.35", "random0.5", "random0.65",
              "first4", "first6", "first8", "budget4", "budget6", "budget8", "fixed_rate2", "fixed_rate3",
              "dispersion"):
        assert n in names, n
    by = {a.name: a for a in cfg.arms}
    assert by["random0.65"].triggers == ("random",) and by["random0.65"].random_p == 0.65
    assert by["first6"].triggers == ("first_n",) and by["first6"].first_n == 6
    assert by["budget8"].triggers == ("budget",) and by["budget8"].budget == 8
    assert by["fixed_rate3"].triggers == ("fixed_rate",) and by["fixed_rate3"].every == 3
    # every steered arm differs from the every-replan ensemble (or, for the Pivot-alone arms, from Pivot at
    # every replan) only in when it asks and how long an answer is held
    trigger_fields = {"name", "triggers", "mode", "every", "threshold_scale", "random_p", "first_n", "budget",
                      "budget_quantile", "budget_score", "dispersion_scale", "min_gap", "hold"}
    refs = {v: {k: x for k, x in vars(ARMS[v]).items() if k not in trigger_fields} for v in ("always", "always_pivot")}
    for a in cfg.arms[1:]:
        ref = refs["always_pivot" if "pivot" in a.name else "always"]
        assert {k: v for k, v in vars(a).items() if k not in trigger_fields} == ref, a.name
    assert by["always_pivot_hold"].min_gap == 1 and by["always_pivot_hold"].hold == 1
    assert by["random0.5_pivot_hold"].min_gap == 0 and by["random0.5_pivot_hold"].hold == 1


def test_alg1_is_the_papers_per_step_calibrated_ensemble_with_every_field_pinned():
    a = ARMS["alg1"]
    assert (a.verifiers, a.weights, a.incorporation, a.guidance_scale, a.guidance_steps) == (
        ("pivot", "primitive"), {"pivot": 0.3, "primitive": 0.7}, "guided", None, 6)  # None: the card's (issue 37)
    assert (a.triggers, a.mode, a.threshold_scale, a.num_paths, a.oracle_error_rate) == (
        ("stac",), "per_step", 1.0, 5, 0.0)


def test_ensemble_arm_is_the_recommended_schedule_and_alg1_keeps_the_old_stac_arm():
    """`ensemble` asks both verifiers every other replan with the hold (eve_gym.stack.RECOMMENDED_SCHEDULE, the
    same arm as `always_hold`); the STAC-triggered ensemble it was until 2026-12-16 is `alg1`, field for field."""
    from eve_gym.eval.config import ArmConfig
    from eve_gym.stack import RECOMMENDED_SCHEDULE

    e = ARMS["ensemble"]
    assert (e.triggers, e.min_gap, e.hold) == tuple(RECOMMENDED_SCHEDULE[k] for k in ("triggers", "min_gap", "hold"))
    assert {k: v for k, v in vars(e).items() if k != "name"} == {
        k: v for k, v in vars(ARMS["always_hold"]).items() if k != "name"}
    old = ArmConfig("alg1", verifiers=("pivot", "primitive"))  # the old ENSEMBLE: the ArmConfig defaults
    assert old == ARMS["alg1"]
    for name in ("table1", "steering", "triggers"):  # the presets that measure the paper's trigger use alg1
        names = [a.name for a in get_preset(name).arms]
        assert "alg1" in names and "ensemble" not in names, name


class _Policy:
    def __init__(self, folder):
        self.checkpoint_dir = str(folder)


def test_arm_trigger_options_scales_the_calibrated_dispersion_threshold(tmp_path):
    import json

    from eve_gym.eval.trigger_options import arm_trigger_options

    (tmp_path / "calibration.json").write_text(json.dumps(
        {"num_candidates": 40, "thresholds": {"per_step": 0.02, "cumulative": 0.08, "dispersion": 0.3}}))
    opts = arm_trigger_options(ARMS["dispersion0.5"], _Policy(tmp_path), 40)
    assert opts["dispersion_threshold"] == 0.15
    opts = arm_trigger_options(ARMS["random0.35"], _Policy(tmp_path), 40)
    assert opts["random_p"] == 0.35 and "dispersion_threshold" not in opts
    assert arm_trigger_options(ARMS["budget4"], _Policy(tmp_path), 40)["budget"] == 4


def test_arm_trigger_options_without_a_dispersion_calibration_names_the_fix(tmp_path):
    import json

    from eve_gym.eval.trigger_options import arm_trigger_options

    (tmp_path / "calibration.json").write_text(json.dumps({"thresholds": {"per_step": 0.02, "cumulative": 0.08}}))
    with pytest.raises(ValueError, match=r"arm 'dispersion': the 'dispersion' trigger needs thresholds\['dispersion'\]"
                                         r".*eve-calibrate"):
        arm_trigger_options(ARMS["dispersion"], _Policy(tmp_path), 40)
    with pytest.raises(ValueError, match="no calibration.json beside the checkpoint"):
        arm_trigger_options(ARMS["dispersion"], _Policy(tmp_path / "missing"), 40)


def test_preflight_refuses_a_dispersion_arm_without_a_calibrated_threshold(tmp_path):
    import dataclasses
    import json
    import shutil

    from eve_gym.eval.config import EvalConfig
    from eve_gym.eval.preflight import ConfigError, check_policies
    from eve_gym.policies.factory import default_checkpoint, load_policy

    src = load_policy(default_checkpoint("PickCube-v1")).checkpoint_dir
    ckpt = shutil.copytree(src, tmp_path / "PickCube-v1-diffusion")
    cal = json.loads((ckpt / "calibration.json").read_text())
    cal["thresholds"].pop("dispersion", None)
    (ckpt / "calibration.json").write_text(json.dumps(cal))
    cfg = EvalConfig(tasks=("PickCube-v1@qpos0.1",), arms=(ARMS["base"], ARMS["random0.5"]), policy=str(ckpt))
    check_policies(cfg)  # no dispersion arm: fine
    with pytest.raises(ConfigError, match="--arms dispersion0.5: .*needs thresholds\\['dispersion'\\]"):
        check_policies(dataclasses.replace(cfg, arms=(ARMS["base"], ARMS["dispersion0.5"])))
    cal["thresholds"]["dispersion"] = 0.2
    (ckpt / "calibration.json").write_text(json.dumps(cal))
    check_policies(dataclasses.replace(cfg, arms=(ARMS["base"], ARMS["dispersion0.5"])))


def test_always_pivot_select_is_always_pivot_with_the_choice_executed_as_sampled():
    a, b = ARMS["always_pivot_select"], ARMS["always_pivot"]
    assert a.incorporation == "select" and b.incorporation == "guided"
    assert {k: v for k, v in vars(a).items() if k not in ("name", "incorporation")} == {
        k: v for k, v in vars(b).items() if k not in ("name", "incorporation")}


def test_lower_rate_schedules_and_their_random_twins():
    """every{k}_hold asks every k-th replan and holds the answer over the k - 1 between; its twin asks with
    probability 1/k and the same hold; nothing else differs from the k = 2 arms (`ensemble`, `always_pivot_hold`
    and their random controls)."""
    from eve_gym.eval.presets import EVERY_K

    assert EVERY_K == (2, 3, 4)
    pairs = {"": ("ensemble", "random0.5_hold"), "_pivot": ("always_pivot_hold", "random0.5_pivot_hold")}
    for who, (regular2, random2) in pairs.items():
        for k in (3, 4):
            regular, twin = ARMS[f"every{k}{who}_hold"], ARMS[f"random_every{k}{who}_hold"]
            assert (regular.triggers, regular.min_gap, regular.hold) == (("always",), k - 1, k - 1)
            assert (twin.triggers, twin.random_p, twin.min_gap, twin.hold) == (("random",), 1 / k, 0, k - 1)
            same = {"triggers", "min_gap", "hold", "random_p", "name"}
            assert {f: v for f, v in vars(regular).items() if f not in same} == {
                f: v for f, v in vars(ARMS[regular2]).items() if f not in same}, regular.name
            assert {f: v for f, v in vars(twin).items() if f not in same} == {
                f: v for f, v in vars(ARMS[random2]).items() if f not in same}, twin.name
        assert (ARMS[regular2].min_gap, ARMS[regular2].hold, ARMS[random2].random_p) == (1, 1, 0.5)  # k = 2


def test_fiper_arms_are_the_schedules_with_the_fiper_trigger_and_have_matched_random_controls():
    from eve_gym.eval.presets import MATCHED_P

    same = lambda a, b, *fields: {k: v for k, v in vars(a).items() if k not in fields} == {  # noqa: E731
        k: v for k, v in vars(b).items() if k not in fields}
    assert ARMS["fiper"].triggers == ARMS["fiper_pivot_hold"].triggers == ("fiper",)
    assert same(ARMS["fiper"], ARMS["ensemble"], "name", "triggers")  # both verifiers, min_gap 1, hold 1
    assert same(ARMS["fiper_pivot_hold"], ARMS["always_pivot_hold"], "name", "triggers")
    for p in MATCHED_P:  # the same-kind random control at any matched rate on a 0.05 grid
        for who, regular in (("", "fiper"), ("_pivot", "fiper_pivot_hold")):
            control = ARMS[f"random{p:g}{who}_hold"]
            assert control.triggers == ("random",) and control.random_p == p and control.hold == 1
            assert same(control, ARMS[regular], "name", "triggers", "random_p", "min_gap"), control.name


class _EmbeddingPolicy(_Policy):
    def encode_obs(self, obs_history):
        return obs_history.flatten(1)


def test_arm_trigger_options_without_a_fiper_calibration_names_the_command(tmp_path):
    from eve_gym.eval.trigger_options import arm_trigger_options

    with pytest.raises(ValueError, match=r"arm 'fiper': the 'fiper' trigger needs fiper.json beside the checkpoint "
                                         r".*`eve-calibrate --task <task> --fiper --write-checkpoint`"):
        arm_trigger_options(ARMS["fiper"], _EmbeddingPolicy(tmp_path), 40)
    with pytest.raises(ValueError, match=r"arm 'fiper_pivot_hold': the 'fiper' trigger needs the policy's "
                                         r"observation embedding \(`encode_obs`\), which _Policy has not"):
        arm_trigger_options(ARMS["fiper_pivot_hold"], _Policy(tmp_path), 40)
    (tmp_path / "fiper.json").write_text('{"thresholds": {"ace": null, "novelty": 0.1}, "alpha": 0.05}')
    with pytest.raises(ValueError, match=r"no finite threshold for \['ace'\].*more --calib-episodes"):
        arm_trigger_options(ARMS["fiper"], _EmbeddingPolicy(tmp_path), 40)
    assert "fiper_thresholds" not in arm_trigger_options(ARMS["ensemble"], _Policy(tmp_path), 40)


def test_preflight_refuses_a_fiper_arm_before_any_episode(tmp_path):
    import shutil

    from eve_gym.eval.config import EvalConfig
    from eve_gym.eval.preflight import ConfigError, check_policies
    from eve_gym.policies.factory import default_checkpoint, load_policy

    ckpt = shutil.copytree(load_policy(default_checkpoint("PickCube-v1")).checkpoint_dir,
                           tmp_path / "PickCube-v1-diffusion")
    for name in ("fiper.json", "fiper_rnd.safetensors"):  # the shipped calibration removed: an uncalibrated copy
        (ckpt / name).unlink(missing_ok=True)
    cfg = EvalConfig(tasks=("PickCube-v1@qpos0.1",), arms=(ARMS["base"], ARMS["fiper"]), policy=str(ckpt))
    with pytest.raises(ConfigError, match="--arms fiper: .*needs fiper.json.*--fiper --write-checkpoint"):
        check_policies(cfg)
