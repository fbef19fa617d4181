"""Rollouts of a trained policy, above both the policy (`stamp_ms`) and the simulators (`envs`): the episode runner,
the evaluation of a checkpoint in its own task, and where the policy's threads go beside the simulator workers."""

from train.rollout.evaluation import RolloutEvaluator, default_max_steps, eval_seeds, format_table, make_batched_env, rollout_spec
from train.rollout.runner import EpisodeResult, EvalResult, EvaluationAborted, run_episodes
from train.rollout.thread_placement import threads_beside

__all__ = ["EpisodeResult", "EvalResult", "EvaluationAborted", "RolloutEvaluator", "default_max_steps", "eval_seeds",
           "format_table", "make_batched_env", "rollout_spec", "run_episodes", "threads_beside"]
