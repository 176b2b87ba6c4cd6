"""eve_gym's Gymnasium wrappers, one per file. Canonical stack order, innermost first:

    env (ManiSkill3, batched torch, B = num_envs)
    -> EpisodeOutcome        per env step: success_once / success_at_end, MS-HAB events and label
    -> ChunkExecution        step(chunk) runs n_action_steps env steps; keeps the (B, O, D) history
    -> CandidateSampling     K candidate chunks for the current observation, one batched call
    -> STACMonitor           MMD between consecutive candidate sets; decides when to verify
    -> VerifierEnsemble      on a trigger: verifiers queried concurrently, answers aggregated into z
    -> GuidedIncorporation   the next step's chunk is steered toward z (guided / average / override / select)

Each wrapper checks at construction that the wrappers it reads from are inside it.
:func:`eve_gym.make_steered` builds this stack. :class:`eve_gym.batched.BatchedEnv` (an adapter,
not a wrapper) presents a plain Gymnasium env with a Box action space, or a Gymnasium vector env,
with the batched torch interface the wrappers use.
"""
from eve_gym.wrappers.candidate_sampling import CandidateSampling, nominal_chunk
from eve_gym.wrappers.chunk_execution import ChunkExecution
from eve_gym.wrappers.episode_outcome import EpisodeOutcome
from eve_gym.wrappers.guided_incorporation import GuidedIncorporation
from eve_gym.wrappers.stac_monitor import STACMonitor
from eve_gym.wrappers.verifier_ensemble import VerifierEnsemble

__all__ = ["CandidateSampling", "ChunkExecution", "EpisodeOutcome", "GuidedIncorporation", "STACMonitor",
           "VerifierEnsemble", "nominal_chunk"]
