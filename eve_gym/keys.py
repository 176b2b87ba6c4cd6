"""The ``info["eve"]`` contract: every sub-key, its leaves, and which wrapper writes them.

There is one top-level key, ``"eve"``, holding a dict. Each wrapper owns one sub-key and raises if
it already exists; it reads only sub-keys written by wrappers inside it. Leaves are tensors with a
leading dimension B (``num_envs``, 1 for a single ManiSkill CPU env): ``torch.bool`` for flags,
``torch.long`` for counts and indices (-1 = none), float for scores. A value not defined for every
env on this step has a sibling mask ``_<name>`` (False = the value is NaN / -1). Per-episode counters
are ``num_<event>`` and are zeroed on (partial) reset. ``timing`` is the one non-batched entry:
seconds of each stage's last call.

| sub-key | writer | leaves (shape, dtype) |
|---|---|---|
| ``chunk`` | ChunkExecution | ``steps`` (B,) long env steps run by the last chunk; ``replan`` (B,) long replans this episode; ``obs_history`` (B,O,D) float the policy's observation history (oldest first); ``idle`` (B,) bool rows that ended before this chunk and wait for their reset (B > 1) |
| ``episode`` | EpisodeOutcome | ``success_once``, ``success_at_end``, ``done`` (B,) bool; ``return`` (B,) float; ``episode_len`` (B,) long; ``failure_mode`` (B,) long (codes of ``ops.failure_modes``), ``_failure_mode`` (B,) bool; ``cumulative_force`` (B,) float; ``labels``/``events``: lists of B python values (set at episode end only) |
| ``candidates`` | CandidateSampling | ``chunks`` (B,K,H,A) float; ``nominal`` (B,) long; ``num_nonfinite`` (B,) long non-finite candidates replaced this episode |
| ``stac`` | STACMonitor | ``score`` (B,) float; ``_score`` (B,) bool; ``cumulative`` (B,) float; ``triggered`` (B,) bool; ``num_triggers`` (B,) long; ``max_score`` (B,) float; ``dispersion`` (B,) float (within-replan spread of the K candidates); ``ace`` (B,) float (FIPER's action-chunk entropy, nats); ``novelty`` (B,) float (FIPER's RND observation novelty, NaN without an RND pair) |
| ``verifiers`` | VerifierEnsemble | ``choice`` (B,J) long (-1 abstain); ``reference`` (B,H,A) float; ``mask`` (B,H,A) bool; ``_reference`` (B,) bool; ``fallback`` (B,) bool; ``num_calls``, ``num_abstentions``, ``num_fallbacks`` (B,) long |
| ``incorporation`` | GuidedIncorporation | ``applied`` (B,) bool; ``ref_distance``, ``nominal_distance``, ``max_abs`` (B,) float; ``diverged`` (B,) bool; ``held`` (B,) bool (a held reference was applied); ``num_interventions``, ``num_held``, ``num_diverged``, ``num_nonfinite`` (B,) long |
| ``timing`` | every wrapper | ``env_s``, ``sample_s``, ``stac_s``, ``verify_s``, ``incorporate_s``: float |
"""
from __future__ import annotations

__all__ = ["EVE", "CHUNK", "EPISODE", "CANDIDATES", "STAC", "VERIFIERS", "INCORPORATION", "TIMING",
           "CONTRACT", "eve_info", "claim"]

EVE = "eve"
CHUNK = "chunk"
EPISODE = "episode"
CANDIDATES = "candidates"
STAC = "stac"
VERIFIERS = "verifiers"
INCORPORATION = "incorporation"
TIMING = "timing"

#: sub-key -> (writer, leaves). A contract test holds the wrappers to this table.
CONTRACT: dict[str, tuple[str, frozenset[str]]] = {
    CHUNK: ("ChunkExecution", frozenset({"steps", "replan", "obs_history", "idle"})),
    EPISODE: ("EpisodeOutcome", frozenset({"success_once", "success_at_end", "done", "return", "episode_len",
                                           "failure_mode", "_failure_mode", "cumulative_force", "labels",
                                           "events"})),
    CANDIDATES: ("CandidateSampling", frozenset({"chunks", "nominal", "num_nonfinite"})),
    STAC: ("STACMonitor", frozenset({"score", "_score", "cumulative", "triggered", "num_triggers",
                                     "max_score", "dispersion", "ace", "novelty"})),
    VERIFIERS: ("VerifierEnsemble", frozenset({"choice", "reference", "mask", "_reference", "fallback",
                                               "num_calls", "num_abstentions", "num_fallbacks"})),
    INCORPORATION: ("GuidedIncorporation", frozenset({"applied", "ref_distance", "nominal_distance",
                                                      "max_abs", "diverged", "num_interventions",
                                                      "num_diverged", "num_nonfinite", "held", "num_held"})),
    TIMING: ("every wrapper", frozenset({"env_s", "sample_s", "stac_s", "verify_s", "incorporate_s"})),
}


def eve_info(info: dict) -> dict:
    """The ``info["eve"]`` dict, created if absent."""
    return info.setdefault(EVE, {})


def claim(info: dict, key: str, value: dict, *, writer: str) -> None:
    """Writes ``info["eve"][key] = value``; raises if another wrapper already wrote ``key``."""
    eve = eve_info(info)
    if key in eve:
        raise RuntimeError(f"{writer}: info['eve'][{key!r}] was already written by an inner wrapper; "
                           "each sub-key has one writer (is this wrapper in the stack twice?)")
    eve[key] = value
