"""Running a trained policy in environments: per-env histories, the episode runner, rollout videos."""

from stamp_ms.rollout.agent import PolicyAgent
from stamp_ms.rollout.runner import EpisodeResult, EvalResult, EvaluationAborted, run_episodes, threads_beside

__all__ = ["EpisodeResult", "EvalResult", "EvaluationAborted", "PolicyAgent", "run_episodes", "threads_beside"]
