"""Learning components of the RES training loop: replay buffer, learner (targets + loss), config and presets."""
from .buffer import EpisodeBatch, EpisodeRecorder, ReplayBuffer
from .config import PRESETS, TASK_DEFAULTS, ConfigError, Preset, TrainConfig, resolve, validate
from .learner import Learner, NonFiniteLossError, value_estimates

__all__ = [
    "EpisodeBatch", "EpisodeRecorder", "ReplayBuffer",
    "PRESETS", "TASK_DEFAULTS", "ConfigError", "Preset", "TrainConfig", "resolve", "validate",
    "Learner", "NonFiniteLossError", "value_estimates",
]
