"""eve-calibrate's thresholds (raw quantile, split conformal, target alarm rate) and trigger report."""
from __future__ import annotations

import json

import numpy as np
import pytest

from eve_gym.eval.calibrate import (
    CalibrateConfig,
    calibration_statistics,
    thresholds_from,
    trigger_report,
)
from eve_gym.reporting.calibration import format_report

NAN = float("nan")


def episode(seed: int, success: bool, scores, dispersion, progress=None) -> dict:
    """A recorded rollout as rollout_scores writes it (scores: replans 1..n; dispersion: 0..n)."""
    n = len(scores)
    return {"seed": seed, "success": success, "scores": list(scores), "dispersion": list(dispersion),
            "progress": list(progress if progress is not None else np.linspace(0.0, 1.0, n + 1))}


def test_thresholds_raw_conformal_and_by_rate_on_synthetic_nominal_rollouts():
    rng = np.random.default_rng(0)
    eps = [episode(i, True, rng.exponential(0.01, 12), rng.exponential(0.1, 13)) for i in range(19)]
    cfg = CalibrateConfig(quantile=0.95, conformal_alpha=0.1, target_rates=(0.25,))
    stats = calibration_statistics(eps)
    raw, conf, by_rate = thresholds_from(stats, cfg)
    per_ep_max = sorted(max(e["scores"]) for e in eps)
    disp_max = sorted(max(e["dispersion"]) for e in eps)
    cum = sorted(sum(e["scores"]) for e in eps)
    assert raw["per_step"] == pytest.approx(np.quantile(per_ep_max, 0.95))
    assert raw["dispersion"] == pytest.approx(np.quantile(disp_max, 0.95))
    assert raw["cumulative"] == pytest.approx(np.quantile(cum, 0.95))
    # conformal: the ceil(20 * 0.9) = 18th smallest of the 19 episode statistics
    assert conf["per_step"] == per_ep_max[17] and conf["dispersion"] == disp_max[17] and conf["cumulative"] == cum[17]
    # a per-step rule at the rate threshold alarms at about a quarter of the nominal replans
    all_disp = np.concatenate([e["dispersion"] for e in eps])
    assert abs(np.mean(all_disp >= by_rate["0.25"]["dispersion"]) - 0.25) < 0.01
    all_stac = np.concatenate([e["scores"] for e in eps])
    assert abs(np.mean(all_stac >= by_rate["0.25"]["per_step"]) - 0.25) < 0.01


def test_conformal_threshold_is_null_when_there_are_too_few_episodes():
    eps = [episode(i, True, [0.01 * (i + 1)], [0.1, 0.2]) for i in range(5)]
    _, conf, _ = thresholds_from(calibration_statistics(eps), CalibrateConfig(conformal_alpha=0.05))
    assert conf == {"cumulative": None, "per_step": None, "dispersion": None}  # ceil(6 * 0.95) = 6 > 5


def test_trigger_report_dispersion_alarms_early_and_stac_late():
    # failures: the candidates spread from the first replan, STAC rises only at replan 8
    n = 10
    fail_scores = [0.001] * 7 + [0.5] * 3          # replans 1..10
    ok_scores = [0.001] * n
    fail_disp = [1.0] * (n + 1)                     # replans 0..10
    ok_disp = [0.1] * (n + 1)
    eps = [episode(i, False, fail_scores, fail_disp) for i in range(4)]
    eps += [episode(10 + i, True, ok_scores, ok_disp) for i in range(6)]
    cfg = CalibrateConfig(first_n=3, random_p=0.5, budget=2, early_replans=5, fixed_every=2)
    thr = {"per_step": 0.1, "cumulative": 0.2, "dispersion": 0.5}
    rep = trigger_report(eps, cfg, thr, {"per_step": 0.1, "cumulative": 0.2, "dispersion": None},
                         {"0.1": {"per_step": 0.1, "cumulative": 0.2, "dispersion": 0.5}})
    assert rep["episodes"] == 10 and rep["failures"] == 4
    d, s, c = rep["dispersion"], rep["stac_per_step"], rep["stac_cumulative"]
    assert (d["tpr"], d["tnr"], d["auroc"], d["auroc_early"]) == (1.0, 1.0, 1.0, 1.0)
    assert d["mean_first_alarm_replan"] == 0.0 and d["alarms_per_episode"] == pytest.approx(0.4 * (n + 1))
    assert (s["tpr"], s["tnr"], s["auroc"]) == (1.0, 1.0, 1.0) and s["mean_first_alarm_replan"] == 8.0
    assert s["auroc_early"] == 0.5  # STAC has not moved yet in the first 5 replans: chance
    assert c["mean_first_alarm_replan"] == 8.0
    assert rep["first_n"]["alarms_per_episode"] == 3.0 and rep["first_n"]["mean_first_alarm_replan"] == 0.0
    assert rep["fixed_rate"]["alarms_per_episode"] == 5.0  # replans 2, 4, 6, 8, 10
    assert rep["always"]["alarms_per_episode"] == n + 1
    assert 0.2 * (n + 1) < rep["random"]["alarms_per_episode"] < 0.8 * (n + 1)
    assert rep["budget"]["alarms_per_episode"] <= 2
    # the conformal row with no threshold (too few episodes) never alarms; the rate rows exist
    assert rep["dispersion_conformal"]["tpr"] == 0.0 and rep["dispersion@0.1"]["tpr"] == 1.0
    text = format_report({"quantile": 0.95, "num_candidates": 40, "thresholds": thr, "held_out": {"t": rep}})
    assert "dispersion@0.1" in text and "AUROC<5" in text


@pytest.mark.sim
@pytest.mark.slow
def test_calibrate_writes_the_dispersion_threshold_on_a_tiny_real_run(tmp_path):
    from eve_gym.eval.calibrate import calibrate

    res = calibrate(CalibrateConfig(calib_episodes=2, eval_tasks=("PickCube-v1@qpos0.2",), eval_episodes=1,
                                    num_candidates=8, out=str(tmp_path), target_rates=(0.25,)))
    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert saved["thresholds"]["dispersion"] > 0 and saved["thresholds"]["per_step"] > 0
    assert set(saved["thresholds_by_rate"]["0.25"]) == {"cumulative", "per_step", "dispersion"}
    assert "thresholds_conformal" in saved  # null entries: 2 episodes are too few for alpha = 0.05
    rep = res["held_out"]["PickCube-v1@qpos0.2"]
    assert {"dispersion", "first_n", "random", "budget", "dispersion@0.25"} <= set(rep)


# ---------------------------------------------------------------- FIPER (issue 37)
def fiper_episode(seed: int, success: bool, ace, embeddings) -> dict:
    """A recorded rollout with FIPER's per-replan ACE and observation embeddings (replans 0..n)."""
    import torch

    n = len(ace) - 1
    return {**episode(seed, success, [0.0] * n, [0.1] * (n + 1)), "ace": list(ace),
            "embeddings": torch.as_tensor(np.asarray(embeddings), dtype=torch.float32)}


def test_fit_fiper_fits_on_one_half_and_sets_the_conformal_thresholds_on_the_other():
    import torch

    from eve_gym.eval.calibrate import fit_fiper
    from eve_gym.eval.trigger_calibration import fiper_thresholds
    from eve_gym.ops.fiper import rnd_score

    rng = np.random.default_rng(0)
    eps = [fiper_episode(100 + i, True, rng.normal(0, 1, 6), rng.normal(0, 1, (6, 4))) for i in range(12)]
    cfg = CalibrateConfig(conformal_alpha=0.2, fiper_window=2, fiper_seed=3, fiper_fit_steps=150, num_candidates=8)
    fip, target, predictor = fit_fiper(eps, cfg)
    fit, held = fip["split"]["fit_episode_seeds"], fip["split"]["threshold_episode_seeds"]
    assert len(fit) == len(held) == 6 and sorted(fit + held) == list(range(100, 112))
    assert fip["rnd"]["in_dim"] == 4 and fip["rnd"]["fit_replans"] == 36 and fip["window"] == 2
    again, _, _ = fit_fiper(eps, cfg)
    assert again["thresholds"] == fip["thresholds"]  # seeded: the same split, fit and thresholds
    by_seed = {e["seed"]: e for e in eps}
    nov = [rnd_score(target, predictor, by_seed[s]["embeddings"]).tolist() for s in held]
    expected = fiper_thresholds([by_seed[s]["ace"] for s in held], nov, window=2, alpha=0.2)
    assert fip["thresholds"] == pytest.approx({"ace": expected["ace"], "novelty": expected["rnd"]})
    # the fitted predictor: familiar embeddings score lower than far ones
    far = torch.full((5, 4), 8.0)
    assert rnd_score(target, predictor, far).min() > rnd_score(target, predictor, by_seed[fit[0]]["embeddings"]).max()
    with pytest.raises(ValueError, match="FIPER needs >= 2 successful calibration episodes"):
        fit_fiper(eps[:1], cfg)


def test_trigger_report_fiper_rows_alarm_when_both_windowed_scores_pass():
    import torch

    from eve_gym.eval.calibrate import fiper_scores
    from eve_gym.ops.fiper import rnd_networks

    target, predictor = rnd_networks(2, seed=0)
    near, far = np.zeros((4, 2)), np.full((4, 2), 50.0)
    eps = [fiper_episode(0, True, [0.0, 0.0, 0.0, 0.0], near),  # neither score high
           fiper_episode(1, False, [0.0, 5.0, 5.0, 5.0], near),  # entropy only
           fiper_episode(2, False, [0.0, 0.0, 0.0, 0.0], far),  # novelty only
           fiper_episode(3, False, [0.0, 5.0, 5.0, 5.0], far)]  # both: the only FIPER alarm
    for e in eps:
        fiper_scores(e, target, predictor, window=2)
    assert eps[1]["ace_windowed"] == [0.0, 2.5, 5.0, 5.0]
    novelty = float(torch.as_tensor(eps[2]["novelty"]).min())
    fiper = {"thresholds": {"ace": 2.0, "novelty": novelty / 2}, "window": 2}
    rep = trigger_report(eps, CalibrateConfig(), {}, fiper=fiper)
    assert rep["fiper"]["tpr"] == pytest.approx(1 / 3) and rep["fiper"]["tnr"] == 1.0
    assert rep["fiper"]["mean_first_alarm_replan"] == 1.0  # the window mean 2.5 passes at replan 1
    assert rep["fiper_ace"]["tpr"] == pytest.approx(2 / 3) and rep["fiper_novelty"]["tpr"] == pytest.approx(2 / 3)
    assert np.isnan(rep["fiper"]["auroc"]) and 0.0 <= rep["fiper_ace"]["auroc"] <= 1.0
    assert "fiper" not in trigger_report(eps, CalibrateConfig(), {})  # no FIPER calibration: no rows
    assert "fiper_novelty" in format_report({"quantile": 0.95, "num_candidates": 40, "thresholds": {},
                                             "held_out": {"t": rep}})


@pytest.mark.sim
@pytest.mark.slow
def test_calibrate_fiper_writes_its_own_files_beside_the_checkpoint_on_a_tiny_real_run(tmp_path):
    import shutil

    from eve_gym.eval.calibrate import calibrate
    from eve_gym.eval.presets import ARMS
    from eve_gym.eval.trigger_options import arm_trigger_options
    from eve_gym.policies.factory import default_checkpoint, load_policy

    ckpt = shutil.copytree(load_policy(default_checkpoint("PickCube-v1")).checkpoint_dir,
                           tmp_path / "PickCube-v1-diffusion")
    for name in ("fiper.json", "fiper_rnd.safetensors"):  # the shipped calibration removed: an uncalibrated copy
        (ckpt / name).unlink(missing_ok=True)
    policy = load_policy(str(ckpt))
    with pytest.raises(ValueError, match="arm 'fiper': the 'fiper' trigger needs fiper.json beside the checkpoint"):
        arm_trigger_options(ARMS["fiper"], policy, 4)
    stac_calibration = (ckpt / "calibration.json").read_bytes()
    res = calibrate(CalibrateConfig(policy=str(ckpt), calib_episodes=3, eval_tasks=("PickCube-v1@qpos0.2",),
                                    eval_episodes=1, num_candidates=4, out=str(tmp_path / "out"), fiper=True,
                                    conformal_alpha=0.5, fiper_fit_steps=50, target_rates=(), write_checkpoint=True))
    assert (ckpt / "calibration.json").read_bytes() == stac_calibration  # never rewritten by --fiper
    saved = json.loads((ckpt / "fiper.json").read_text())
    assert saved == json.loads((tmp_path / "out" / "fiper.json").read_text())
    assert (ckpt / "fiper_rnd.safetensors").is_file()
    assert saved["rnd"]["in_dim"] == policy.encode_obs(torch_zeros(policy)).shape[-1]
    assert saved["window"] == 3 and saved["alpha"] == 0.5 and saved["policy"] == "PickCube-v1-diffusion"
    assert set(res["held_out"]["PickCube-v1@qpos0.2"]) >= {"fiper", "fiper_ace", "fiper_novelty", "dispersion"}
    opts = arm_trigger_options(ARMS["fiper"], policy, 4)
    assert opts["fiper_thresholds"] == (saved["thresholds"]["ace"], saved["thresholds"]["novelty"])
    assert opts["fiper_window"] == 3 and opts["embed_fn"](torch_zeros(policy)).shape == (1, saved["rnd"]["in_dim"])


def torch_zeros(policy):
    import torch

    return torch.zeros(1, policy.config.n_obs_steps, policy.config.obs_dim_raw)
