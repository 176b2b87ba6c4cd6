"""Named evaluation presets (Python, not YAML): ``eve-eval --preset NAME``."""
from __future__ import annotations

import dataclasses

from eve_gym.eval.config import ArmConfig, EvalConfig

__all__ = ["ARMS", "DEFAULT_ARM", "PRESETS", "get_preset"]

BASE = ArmConfig("base", triggers=("never",))
PIVOT = ArmConfig("pivot", verifiers=("pivot",), weights=(1.0, 0.0))
PRIMITIVE = ArmConfig("primitive", verifiers=("primitive",), weights=(0.0, 1.0))
#: the ``ensemble`` arm: both verifiers on the schedule the frontier recommends (docs/results.md "When to ask":
#: no informed trigger beat a blind schedule at the same number of calls; asking every other replan and letting
#: the answer's unexpired half guide the replan between beat its random-timing control on PickCube-v1). Until
#: 2026-12-16 ``ensemble`` was the STAC-triggered arm, now ``alg1``: the committed run folders from before keep the
#: old name with the old configuration in their manifest.json.
ENSEMBLE = ArmConfig("ensemble", verifiers=("pivot", "primitive"), triggers=("always",), min_gap=1, hold=1)
#: the EVE paper's Algorithm 1 as measured here, every field pinned so that it stays the same arm when
#: the defaults (or the ``ensemble`` arm) change: the oracle ensemble (pivot 0.3, primitive 0.7), guided
#: incorporation (the policy's own scale, from its card: 2 for the diffusion policies, as every diffusion result
#: was measured, 7.5 for the flow policies, issue 37; last 6 steps), asked when this replan's STAC score >= the
#: calibrated per-step threshold (the 0.95 quantile of successful nominal episodes' maximum per-replan score).
#: The template of the STAC-triggered and trigger ablations below (each replaces what it varies and its name).
ALG1 = ArmConfig("alg1", verifiers=("pivot", "primitive"), weights=(0.3, 0.7), incorporation="guided",
                 guidance_scale=None, guidance_steps=6, triggers=("stac",), mode="per_step", every=2, num_paths=5,
                 oracle_error_rate=0.0, threshold_scale=1.0)

#: the when-to-ask frontier (issue 13): blind schedules at several budgets and the informed triggers
RANDOM_P = (0.2, 0.35, 0.5, 0.65, 0.8)
FIRST_N = (4, 6, 8)
BUDGETS = (4, 6, 8)
FIXED_EVERY = (2, 3)
DISPERSION_SCALES = (1.0, 0.75, 0.5)

#: arms selectable by name with --arms
ARMS: dict[str, ArmConfig] = {a.name: a for a in [
    BASE, PIVOT, PRIMITIVE, ENSEMBLE,
    dataclasses.replace(ALG1, name="resample", guidance_scale=0.0),
    dataclasses.replace(ALG1, name="override", incorporation="override"),
    dataclasses.replace(ALG1, name="average", incorporation="average"),
    dataclasses.replace(ALG1, name="select", incorporation="select"),
    dataclasses.replace(ALG1, name="always", triggers=("always",)),
    # same order of calls as the per-step STAC ensemble (~2-3 interventions per 19 replans)
    dataclasses.replace(ALG1, name="fixed_rate", triggers=("fixed_rate",), every=6),
    dataclasses.replace(ALG1, name="progress", triggers=("progress",)),
    dataclasses.replace(ALG1, name="stac_or_progress", triggers=("stac", "progress")),
    dataclasses.replace(ALG1, name="cumulative", mode="cumulative"),
    *[dataclasses.replace(ALG1, name=f"w{w:g}", guidance_scale=w) for w in (0.5, 1, 5, 10)],
    *[dataclasses.replace(PIVOT, name=f"paths{n}", num_paths=n) for n in (3, 7)],
    *[dataclasses.replace(ALG1, name=f"pivot{p:g}", weights=(p, 1 - p)) for p in (0.1, 0.5, 0.7)],
    *[dataclasses.replace(ALG1, name=f"err{e:g}", oracle_error_rate=e) for e in (0.25, 0.5, 1.0)],
    # trigger-threshold ablation: the calibrated threshold times 0.5 / 0.75, per-step and cumulative
    *[dataclasses.replace(ALG1, name=f"thr{t:g}", threshold_scale=t) for t in (0.5, 0.75)],
    *[dataclasses.replace(ALG1, name=f"cumulative_thr{t:g}", mode="cumulative", threshold_scale=t)
      for t in (0.25, 0.5, 0.75)],
    # when to ask (issue 13): the blind controls, front-loading, a per-episode budget, chunk dispersion
    ALG1,
    *[dataclasses.replace(ALG1, name=f"random{p:g}", triggers=("random",), random_p=p) for p in RANDOM_P],
    *[dataclasses.replace(ALG1, name=f"first{n}", triggers=("first_n",), first_n=n) for n in FIRST_N],
    *[dataclasses.replace(ALG1, name=f"fixed_rate{e}", triggers=("fixed_rate",), every=e) for e in FIXED_EVERY],
    *[dataclasses.replace(ALG1, name=f"budget{m}", triggers=("budget",), budget=m) for m in BUDGETS],
    *[dataclasses.replace(ALG1, name=f"budget{m}_disp", triggers=("budget",), budget=m, budget_score="dispersion")
      for m in BUDGETS],
    *[dataclasses.replace(ALG1, name="dispersion" if d == 1 else f"dispersion{d:g}", triggers=("dispersion",),
                          dispersion_scale=d) for d in DISPERSION_SCALES],
    # ask at most every other replan, the last answer's unexpired half guiding the replan between (hold)
    dataclasses.replace(ALG1, name="always_hold", triggers=("always",), min_gap=1, hold=1),
    # the event trigger: ask before the task's key event (the grasp), every replan / every other with hold
    dataclasses.replace(ALG1, name="event", triggers=("event",)),
    dataclasses.replace(ALG1, name="event_hold", triggers=("event",), min_gap=1, hold=1),
    # matched-budget blind controls for the held arms: Bernoulli asks, the same hold between them
    *[dataclasses.replace(ALG1, name=f"random{p:g}_hold", triggers=("random",), random_p=p, hold=1)
      for p in RANDOM_P],
    dataclasses.replace(ALG1, name="steps_all", guidance_steps=None),
    dataclasses.replace(ALG1, name="steps2", guidance_steps=2),
    # oracle best-of-K ceiling: the oracle scores all K candidates at every replan, the best is executed
    ArmConfig("ceiling", verifiers=("pivot",), weights=(1.0, 0.0), incorporation="select", triggers=("always",),
              num_paths=40),
    # rollout best-of-K ceiling: the privileged simulator verifier executes every candidate from the saved state
    # and the one with the highest summed reward is executed (eve_gym.verifiers.rollout; not a VLM)
    ArmConfig("rollout_ceiling", verifiers=("rollout",), incorporation="select", triggers=("always",), num_paths=64),
    # the rollout verifier with each incorporator that needs no denoiser (any SB3 agent: docs/any_env.md)
    *[ArmConfig(f"rollout_{m}", verifiers=("rollout",), incorporation=m, triggers=("always",), num_paths=64)
      for m in ("select", "override", "average")],
]}

# The same ablations in the "verify at every replan" regime, where interventions are frequent enough to
# tell incorporators, verifiers and controls apart (with the calibrated per-step trigger they are rare).
for _name in ("resample", "pivot", "primitive", "average", "override", "select", "w0.5", "w5", "err0.5", "err1",
              "paths3", "paths7", "pivot0.1", "pivot0.5", "pivot0.7", "err0.25", "w1", "w10"):
    ARMS[f"always_{_name}"] = dataclasses.replace(ARMS[_name], name=f"always_{_name}", triggers=("always",))

# Pivot at every replan with its chosen candidate executed as sampled (no re-denoising): against `always_pivot`
# (guided toward the same choice) it says how much of the choice guided incorporation keeps
ARMS["always_pivot_select"] = dataclasses.replace(ARMS["always_pivot"], name="always_pivot_select",
                                                  incorporation="select")

# The oracle Pivot gated on the nominal chunk: it answers "none" (the policy's own chunk runs) unless a drawn
# path beats the nominal by 5 mm, the primitive oracle's own min_improvement_m (issue 12: guidance that
# disturbs a phase going well).
for _name in ("always", "always_pivot", "ceiling"):
    ARMS[f"{_name}_gated"] = dataclasses.replace(ARMS[_name], name=f"{_name}_gated", oracle_margin_m=0.005)

# The Primitive with a shorter nudge (2.5 cm instead of 5): on PushCube the oracle Primitive's reposition answers
# point the right way (toward the point behind the cube) and still lose episodes (docs/results.md, flow PushCube)
for _name in ("always", "always_primitive"):
    ARMS[f"{_name}_m0.025"] = dataclasses.replace(ARMS[_name], name=f"{_name}_m0.025", primitive_magnitude_m=0.025)

# The ensemble with the oracle Primitive compared with the policy's own chunk, not with the arm standing still: it
# nudges only where its 5 cm move beats where the nominal chunk takes the TCP (docs/results/diagnosis/
# pixel_primitive.md: on PutCubeOnPlatePixels-v1 the pixel policy covers ~20 cm per chunk toward the cube, so a
# nudge judged against standing still brakes it and its fingers close above the cube)
ARMS["ensemble_nominal"] = dataclasses.replace(ENSEMBLE, name="ensemble_nominal", oracle_primitive_baseline="nominal")

# Pivot alone (one call per ask, ~half the ensemble's calls at every replan), with the reference hold:
# asked every other replan (always), before the grasp (event), and the matched-budget random controls
# with the same verifier and hold, Bernoulli(p) asks with no gap (the control isolates *when* from *whom*
# and *how*; random0.5_pivot_hold asks about as often as always_pivot_hold).
for _trig, _kw in (("always", {"triggers": ("always",)}), ("event", {"triggers": ("event",)})):
    ARMS[f"{_trig}_pivot_hold"] = dataclasses.replace(PIVOT, name=f"{_trig}_pivot_hold", min_gap=1, hold=1, **_kw)
# Pivot at every replan while the task's key event (the grasp) does not hold, never while it holds (a grasp is not
# steered): every PickCube rescue starts before the grasp (docs/results.md, per-phase diagnosis)
ARMS["event_pivot"] = dataclasses.replace(PIVOT, name="event_pivot", triggers=("event",))
for _p in RANDOM_P:
    ARMS[f"random{_p:g}_pivot_hold"] = dataclasses.replace(PIVOT, name=f"random{_p:g}_pivot_hold",
                                                           triggers=("random",), random_p=_p, hold=1)

# The regular schedule at lower rates (issue 37): ask every k-th replan (min_gap k - 1), the answer held over the
# k - 1 replans between (hold k - 1): `every{k}_hold` (both verifiers) and `every{k}_pivot_hold` (Pivot), each
# beside its random-timing twin `random_every{k}_...`: Bernoulli(1/k) asks, the same hold, no gap (as many calls
# on average). k = 2 are the arms already measured under their own names: `ensemble`, `always_pivot_hold`,
# `random0.5_hold` and `random0.5_pivot_hold`.
# NOTE: a held answer is shifted by the rows executed since (ops.incorporation.shift_reference); with the shipped
# chunks (H = 16, 8 rows executed per replan) it has rows left for one replan only, so for k >= 3 the replans
# after the first between run the policy's own chunk: the hold cannot cover more than H / n_action_steps - 1
# (the `_extend` arms below grow it back from the nearest candidate; measured: docs/results.md, "A schedule that
# asks less").
EVERY_K = (2, 3, 4)
for _k in EVERY_K[1:]:
    _kw = {"triggers": ("always",), "min_gap": _k - 1, "hold": _k - 1}
    ARMS[f"every{_k}_hold"] = dataclasses.replace(ENSEMBLE, name=f"every{_k}_hold", **_kw)
    ARMS[f"every{_k}_pivot_hold"] = dataclasses.replace(PIVOT, name=f"every{_k}_pivot_hold", **_kw)
    _rnd = {"triggers": ("random",), "random_p": 1 / _k, "min_gap": 0, "hold": _k - 1}
    ARMS[f"random_every{_k}_hold"] = dataclasses.replace(ENSEMBLE, name=f"random_every{_k}_hold", **_rnd)
    ARMS[f"random_every{_k}_pivot_hold"] = dataclasses.replace(PIVOT, name=f"random_every{_k}_pivot_hold", **_rnd)

# The same schedules with the held answer extended (issue 37: the guided share of replans, not the timing, set the
# gain of k >= 3, docs/results.md "A schedule that asks less"): at each held replan the answer is grown back to the
# full chunk from the candidate nearest its rows (ArmConfig.hold_extend), so it guides all k - 1 replans between
# asks. `every{k}_pivot_extend` beside its random-timing twin `random_every{k}_pivot_extend` (the same extension).
for _k in EVERY_K[1:]:
    for _name in (f"every{_k}_pivot", f"random_every{_k}_pivot"):
        ARMS[f"{_name}_extend"] = dataclasses.replace(ARMS[f"{_name}_hold"], name=f"{_name}_extend", hold_extend=True)

# FIPER's trigger (issue 37; Römer et al. 2025): ask when both FIPER scores, windowed, pass their conformal
# thresholds (fiper.json beside the checkpoint: `eve-calibrate --task <task> --fiper --write-checkpoint`), with the
# schedule's gap and hold: `fiper` both verifiers (the `ensemble` arm's min_gap 1 / hold 1), `fiper_pivot_hold`
# Pivot alone (as `always_pivot_hold`). Their same-kind random controls at matched calls are random{p}_hold and
# random{p}_pivot_hold (Bernoulli(p) asks, the same verifiers, weights and hold, no gap), with p the fiper run's
# verifier calls per replan; a FIPER alarm is rarer than the RANDOM_P grid, so every p on a 0.05 grid is an arm.
ARMS["fiper"] = dataclasses.replace(ENSEMBLE, name="fiper", triggers=("fiper",))
ARMS["fiper_pivot_hold"] = dataclasses.replace(PIVOT, name="fiper_pivot_hold", triggers=("fiper",), min_gap=1, hold=1)
MATCHED_P = tuple(round(0.05 * i, 2) for i in range(1, 20))
for _p in MATCHED_P:
    if f"random{_p:g}_hold" not in ARMS:
        ARMS[f"random{_p:g}_hold"] = dataclasses.replace(ALG1, name=f"random{_p:g}_hold", triggers=("random",),
                                                         random_p=_p, hold=1)
        ARMS[f"random{_p:g}_pivot_hold"] = dataclasses.replace(PIVOT, name=f"random{_p:g}_pivot_hold",
                                                               triggers=("random",), random_p=_p, hold=1)

#: the default arm: what ``eve_gym.make`` and ``make demo`` steer with when no arm is named. Chosen by the rule
#: written before its runs (docs/results.md, "Choosing the default arm"; computed by
#: ``eve_gym.reporting.default_rule`` over every row of "Where steering pays"): the arm whose smallest paired gain
#: over the 13 rows is largest. ``always_pivot_hold`` (Pivot alone every other replan, its answer held one replan)
#: scores +0.00 (its worst rows are the two Fetch ones) at 6.4 calls per episode; ``ensemble`` (both verifiers on
#: the same schedule) -0.60 at 14.0, the oracle Primitive's nudges costing the pixel policies up to 60 points. No
#: family beats the overall choice by more than 0.05 on its own rows, so there is one default.
DEFAULT_ARM = "always_pivot_hold"

SHIFTED = ("PickCube-v1@qpos0.1", "PushCube-v1@qpos0.1")

PRESETS: dict[str, EvalConfig] = {
    # make demo: a few minutes on 2 cores. Base, the default arm (DEFAULT_ARM: Pivot every other replan, the answer
    # held between) and the oracle ensemble at every replan
    "demo": EvalConfig(tasks=("PickCube-v1@qpos0.1",), arms=(BASE, ARMS[DEFAULT_ARM], ARMS["always"]),
                       episodes=16, workers=2, videos=1),
    # Table-1-style comparison: each verifier with the calibrated STAC trigger, and verifying at every replan
    "table1": EvalConfig(tasks=SHIFTED, arms=(BASE, PIVOT, PRIMITIVE, ALG1, ARMS["always_pivot"],
                                              ARMS["always_primitive"], ARMS["always"]), episodes=100, workers=2),
    # the first measured effect of steering and its controls (issue 7)
    "steering": EvalConfig(tasks=SHIFTED, arms=(BASE, ALG1, ARMS["cumulative"], ARMS["resample"],
                                                ARMS["fixed_rate"], ARMS["always"], ARMS["ceiling"]),
                           episodes=100, workers=2),
    # base-policy success per task and shift variant (issue 6): base arm only, K = 8 to keep it cheap
    # (size<s> and goal<d> do not apply to StackCube: its cube sizes are literals and its goal is a cube)
    "shifts": EvalConfig(tasks=tuple(f"{t}{s}" for t in ("PickCube-v1", "PushCube-v1", "StackCube-v1") for s in (
        "", "@qpos0.1", "@qpos0.2", "@qpos0.3", "@anoise0.3", "@delay2", "@table0.05", "@table-0.05", "@size0.6",
        "@size1.5", "@mass5", "@mass10", "@fric0.02", "@goal0.1", "@cam0.05")
        if not (t == "StackCube-v1" and s[1:5] in ("size", "goal"))),
                         arms=(BASE,), episodes=50, num_candidates=8, workers=2),
    # ablations of the steering machinery, in the verify-every-replan regime (with the calibrated
    # trigger interventions are too rare, ~0.8 per episode, to tell the variants apart)
    "incorporators": EvalConfig(tasks=SHIFTED[:1], arms=(BASE, *[ARMS[f"always{a}"] for a in (
        "", "_average", "_override", "_select", "_resample")]), episodes=100, workers=2),
    "guidance": EvalConfig(tasks=SHIFTED[:1], arms=(BASE, *[ARMS[f"always{a}"] for a in (
        "_w0.5", "_w1", "", "_w5", "_w10")]), episodes=100, workers=2),
    "paths": EvalConfig(tasks=SHIFTED[:1], arms=(BASE, *[ARMS[f"always_{a}"] for a in (
        "paths3", "pivot", "paths7")]), episodes=100, workers=2),
    "weights": EvalConfig(tasks=SHIFTED[:1], arms=(BASE, *[ARMS[f"always{a}"] for a in (
        "_pivot0.1", "", "_pivot0.5", "_pivot0.7")]), episodes=100, workers=2),
    "oracle_error": EvalConfig(tasks=SHIFTED[:1], arms=(BASE, *[ARMS[f"always{a}"] for a in (
        "", "_err0.25", "_err0.5", "_err1")]), episodes=100, workers=2),
    # trigger threshold and mode, and the other detectors (calibrated thresholds from the checkpoint)
    "triggers": EvalConfig(tasks=SHIFTED[:1], arms=(BASE, ALG1, ARMS["thr0.75"], ARMS["thr0.5"], ARMS["cumulative"],
                                                    ARMS["cumulative_thr0.75"], ARMS["cumulative_thr0.5"],
                                                    ARMS["cumulative_thr0.25"],
                                                    ARMS["progress"], ARMS["stac_or_progress"], ARMS["fixed_rate"]),
                           episodes=100, workers=2),
    # base success and the oracle best-of-K ceiling per shift kind and level (issue 6)
    "ceilings": EvalConfig(tasks=tuple(f"PickCube-v1@{s}" for s in (
        "qpos0.2", "qpos0.3", "anoise0.3", "delay2", "table-0.05", "size1.5", "mass10")),
        arms=(BASE, ARMS["ceiling"]), episodes=30, workers=2),
    # the cost-benefit frontier of when to ask (issue 13): success against verifier calls per episode, one
    # point per trigger; the random arms are the matched-budget controls (random0.65 ~ cumulative_thr0.25's calls)
    "frontier": EvalConfig(tasks=SHIFTED, arms=(BASE, ARMS["always"], ALG1, ARMS["thr0.5"], ARMS["cumulative"],
                                                *[ARMS[f"cumulative_thr{t:g}"] for t in (0.75, 0.5, 0.25)],
                                                *[ARMS[f"random{p:g}"] for p in RANDOM_P],
                                                *[ARMS[f"fixed_rate{e}"] for e in FIXED_EVERY],
                                                *[ARMS[f"first{n}"] for n in FIRST_N],
                                                *[ARMS[f"budget{m}"] for m in BUDGETS],
                                                ARMS["budget6_disp"], ARMS["dispersion"], ARMS["dispersion0.5"],
                                                ARMS["progress"], ARMS["always_pivot"], ARMS["always_hold"],
                                                ARMS["always_pivot_hold"], ARMS["random0.5_pivot_hold"]),
                           episodes=100, workers=2),
    "cost": EvalConfig(tasks=SHIFTED[:1], arms=(BASE, ALG1, ENSEMBLE, ARMS["always"], ARMS["fixed_rate"]),
                       episodes=100, workers=2),
    # the worked example outside ManiSkill (docs/any_env.md): an SB3 SAC agent on Pendulum-v1, heavier pendulum
    "pendulum": EvalConfig(tasks=("Pendulum-v1@mass3",), arms=(BASE, *[ARMS[f"rollout_{m}"] for m in (
        "select", "average")]), episodes=100, num_candidates=4, workers=2),
    # CI smoke: one task, two arms, two short episodes
    # (verify at every replan, so that a 1-episode run exercises every stage)
    "smoke": EvalConfig(tasks=("PickCube-v1@qpos0.2",), arms=(BASE, ARMS["always"]), episodes=2, num_candidates=8,
                        workers=1),
}


def get_preset(name: str) -> EvalConfig:
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name]
