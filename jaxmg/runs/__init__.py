"""Run folders and what every command reads from them: checkpoints, restoring a trained policy, rollouts of
controllers over attack cases, the recovery figures of the evaluation suite and the baselines' gains.

The layer above :mod:`jaxmg.rl`: the training, evaluation and validation commands share these modules.
"""
