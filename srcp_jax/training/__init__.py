"""Training loops: vectorised pretraining (`pretrain`) and checkpoints / fine-tuning handoff
(`checkpoint`)."""

from srcp_jax.training.pretrain import (
    PretrainConfig,
    Pretrainer,
    PretrainState,
    TrainResult,
    mean_episode_steps,
    resolve_sac_config,
    select_seed,
    train,
)

__all__ = [
    "PretrainConfig",
    "Pretrainer",
    "PretrainState",
    "TrainResult",
    "mean_episode_steps",
    "resolve_sac_config",
    "select_seed",
    "train",
]
