"""One verifier factory: a backend name and a verifier kind -> the verifier that ``eve-eval`` asks.

Backends (:data:`BACKENDS`):

* ``"oracle"``: :class:`~eve_gym.verifiers.oracle.OracleVerifier`, which reads the simulator state
  (the offline default; no VLM);
* ``"vlm"``: :class:`~eve_gym.verifiers.pivot.PivotVerifier` / :class:`~eve_gym.verifiers.primitive.PrimitiveVerifier`
  asking an OpenAI-compatible server through :class:`~eve_gym.verifiers.client.VLMClient` (``base_urls``,
  ``model``, ``timeout_s``, ``max_concurrency``, ``image_size``), one client per verifier;
* ``"pixel"``: the same VLM path asking this process's image-only server
  (:mod:`eve_gym.verifiers.pixel_backend`, started on first use) in place of ``base_urls`` and ``model``;
* ``"rollout"``: :class:`~eve_gym.verifiers.rollout.RolloutVerifier`, the privileged simulator verifier
  (executes each candidate on the saved env state), whatever ``kind``.

:func:`make_verifiers` builds an arm's verifiers and their aggregation weights by name;
:func:`parse_verifier_name` reads the ``eve-verify`` spelling (``pivot``, ``oracle-primitive``, ``oracle``).

Example:
    >>> from eve_gym.tasks import TASKS
    >>> vs, weights = make_verifiers("oracle", ("pivot", "primitive"), {"pivot": 0.3, "primitive": 0.7},
    ...                              task=TASKS["PickCube-v1"])
    >>> [type(v).__name__ for v in vs]
    ['OracleVerifier', 'OracleVerifier']
    >>> weights
    {'oracle-pivot': 0.3, 'oracle-primitive': 0.7}
    >>> make_verifier("gpt", "pivot", task=TASKS["PickCube-v1"])
    Traceback (most recent call last):
    ...
    ValueError: unknown verifier backend 'gpt'; known: oracle, vlm, pixel, rollout
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from eve_gym.verifiers.client import VLMClient
from eve_gym.verifiers.oracle import OracleVerifier
from eve_gym.verifiers.pivot import PivotVerifier
from eve_gym.verifiers.pixel_backend import MODEL, shared_server
from eve_gym.verifiers.primitive import PrimitiveVerifier
from eve_gym.verifiers.rollout import RolloutVerifier

__all__ = ["BACKENDS", "KINDS", "check_backend", "make_verifier", "make_verifiers", "parse_verifier_name"]

#: the verifier backends the factory builds
BACKENDS = ("oracle", "vlm", "pixel", "rollout")
#: the kinds of question a verifier answers (the rollout verifier answers its own)
KINDS = ("pivot", "primitive")


def check_backend(backend: str) -> str:
    """``backend`` if the factory knows it; else a one-line ``ValueError`` naming the known ones."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown verifier backend {backend!r}; known: {', '.join(BACKENDS)}")
    return backend


def parse_verifier_name(name: str) -> list[tuple[str, str]]:
    """``[(backend, kind)]`` of an ``eve-verify`` name: ``pivot`` / ``primitive`` (VLM), ``oracle-<kind>``,
    ``pixel-<kind>``, ``oracle`` or ``pixel`` (both kinds), ``rollout``.

    Example:
        >>> parse_verifier_name("oracle")
        [('oracle', 'pivot'), ('oracle', 'primitive')]
        >>> parse_verifier_name("primitive")
        [('vlm', 'primitive')]
    """
    if name in KINDS:
        return [("vlm", name)]
    if name in ("oracle", "pixel"):
        return [(name, k) for k in KINDS]
    if name == "rollout":
        return [("rollout", "rollout")]
    backend, _, kind = name.partition("-")
    if backend in ("oracle", "vlm", "pixel") and kind in KINDS:
        return [(backend, kind)]
    raise ValueError(
        f"unknown verifier {name!r}; known: pivot, primitive, oracle, pixel, rollout, "
        f"or <oracle|vlm|pixel>-<pivot|primitive>"
    )


def make_verifier(
    backend: str,
    kind: str = "pivot",
    *,
    task,
    seed: int = 0,
    num_paths: int = 5,
    magnitude_m: float = 0.05,
    error_rate: float = 0.0,
    margin_m: float = 0.0,
    primitive_baseline: str = "stay",
    base_urls: Sequence[str] = (),
    model: str = "",
    timeout_s: float = 60.0,
    max_concurrency: int = 8,
    image_size: int | None = 448,
    env=None,
    policy=None,
    num_candidates: int | None = None,
):
    """One verifier of ``backend`` answering ``kind`` ("pivot" or "primitive") on ``task``'s camera.

    ``num_paths``: the candidates a Pivot verifier draws (the rollout verifier executes that many, or all
    K when ``num_paths >= num_candidates``); ``magnitude_m``: a Primitive nudge's length; ``error_rate``,
    ``margin_m``: the oracle's random answers and its Pivot margin; ``primitive_baseline``: what the oracle
    Primitive compares a primitive with ("stay" or "nominal", :class:`~eve_gym.verifiers.oracle.OracleVerifier`).
    The client options reach the VLM and pixel backends; ``env`` and ``policy`` the rollout verifier (which
    continues with the policy's mean action for ``task.rollout_lookahead`` steps).
    """
    check_backend(backend)
    if backend == "rollout":
        everything = num_candidates is not None and num_paths >= num_candidates
        look = int(getattr(task, "rollout_lookahead", 0))  # gym tasks: continue with the policy's mean action
        return RolloutVerifier(
            env,
            num_paths=None if everything else num_paths,
            lookahead=look,
            continuation=task.rollout_continuation(policy) if look else None,
        )
    if kind not in KINDS:
        raise ValueError(f"unknown verifier kind {kind!r} for backend {backend!r}; known: {', '.join(KINDS)}")
    if backend == "oracle":
        return OracleVerifier(
            kind,
            target_fn=task.oracle,
            num_paths=num_paths,
            camera=task.camera,
            error_rate=error_rate,
            pivot_margin_m=margin_m,
            primitive_baseline=primitive_baseline,
            magnitude_m=magnitude_m,
            seed=seed,
        )

    urls = list(base_urls)
    if backend == "pixel":  # the image-only verifier on loopback, one per process
        urls, model = [shared_server().base_url], MODEL
    client = VLMClient(urls, model, timeout_s=timeout_s, max_concurrency=max_concurrency, image_size=image_size)
    if kind == "pivot":
        return PivotVerifier(client, num_paths=num_paths, camera=task.camera, seed=seed)
    return PrimitiveVerifier(client, camera=task.camera, magnitude_m=magnitude_m, seed=seed)


def make_verifiers(
    backend: str, kinds: Sequence[str], weights: Mapping[str, float], *, task, **options: Any
) -> tuple[list, dict[str, float]]:
    """``(verifiers, {verifier name: weight})``: one verifier of ``backend`` per kind in ``kinds``, each
    weighted by ``weights[kind]``; ``kinds == ("rollout",)`` is the rollout verifier alone, weight 1, on any
    backend. ``options``: those of :func:`make_verifier`."""
    if tuple(kinds) == ("rollout",):
        return [make_verifier("rollout", task=task, **options)], {"rollout": 1.0}
    check_backend(backend)
    vs = [make_verifier(backend, k, task=task, **options) for k in kinds]
    return vs, {v.name: float(weights[k]) for v, k in zip(vs, kinds)}
