"""RES for BenchMARL: the algorithms `ResQmix` and `ResVdn` and their configs.

Needs the `benchmarl` extra (`pip install "res_core[benchmarl]"`: benchmarl 1.5, torchrl 0.11).
Importing this module registers them with BenchMARL as "resqmix" and "resvdn". Two routes:

    from benchmarl.experiment import Experiment
    from res_core.benchmarl import ResQmixConfig
    Experiment(task=..., algorithm_config=ResQmixConfig.get_from_yaml(), model_config=..., ...).run()

    python -m res_core.benchmarl algorithm=resqmix task=vmas/balance     # hydra, BenchMARL's options

They are BenchMARL's Qmix and Vdn with `res_core.torchrl.RESQMixerLoss` as the loss (RES's
softmax target with double estimators, plus res_lambda·(Q_tot - R)^2) and `process_batch`
attaching each transition's discounted return R with `res_core.torchrl.EpisodeReturns`: a
transition enters the replay buffer when its episode has ended (exact R), in the iteration
whose frames hold that end. `target="max"` gives QMIX/VDN with a double-Q max target. The
pending episodes are part of BenchMARL's checkpoints (`_CheckpointedReturns`).

Recurrent models (BenchMARL's GRU/LSTM): BenchMARL stores and samples fixed-length rows (one
env's T frames of one iteration), which enter the buffer as they are; `sequence_returns` gives
each transition its R where the row holds its episode's end, and the transitions of an episode
running at the row's end are left out of the regularizer (not of the TD loss). RESQMixerLoss
values the next states of a row with the hidden state an uninterrupted run has there.
"""

from __future__ import annotations

import warnings
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Dict, Tuple, Type

import torch

try:
    from benchmarl.algorithms import Qmix, QmixConfig, Vdn, VdnConfig, algorithm_config_registry
    from benchmarl.algorithms.common import Algorithm
    from tensordict import TensorDictBase
    from tensordict.nn import TensorDictModule
    from torchrl.objectives import LossModule, ValueEstimators
except ImportError as err:  # pragma: no cover - exercised in a subprocess without benchmarl
    raise ImportError(f"res_core.benchmarl needs the benchmarl extra: pip install \"res_core[benchmarl]\" "
                      f"(benchmarl>=1.5.2,<1.6); {err}") from err

from .torchrl import EpisodeReturns, RESQMixerLoss, sequence_returns

__all__ = ["ResQmix", "ResQmixConfig", "ResVdn", "ResVdnConfig", "CONFIG_DIR", "register"]

CONFIG_DIR = Path(__file__).with_name("benchmarl_conf")
"""The hydra config directory: config.yaml (BenchMARL's, plus its conf on the search path) and
algorithm/resqmix.yaml, algorithm/resvdn.yaml."""


class _ResMixin:
    """What ResQmix and ResVdn add to BenchMARL's Qmix and Vdn: the loss and the returns."""

    def _res_init(self, res_beta, res_lambda, target):
        self.res_beta, self.res_lambda, self.target = res_beta, res_lambda, target
        self._returns: Dict[str, EpisodeReturns] = {}

    def _get_loss(self, group: str, policy_for_loss: TensorDictModule, continuous: bool) -> Tuple[LossModule, bool]:
        if continuous:
            raise NotImplementedError(f"{type(self).__name__} is not compatible with continuous actions.")
        loss_module = RESQMixerLoss(policy_for_loss, self.get_mixer(group), res_beta=self.res_beta,
                                    res_lambda=self.res_lambda, target=self.target, delay_value=self.delay_value,
                                    loss_function=self.loss_function, action_space=self.action_spec[group, "action"])
        loss_module.set_keys(reward="reward", action=(group, "action"), done="done", terminated="terminated",
                             action_value=(group, "action_value"), local_value=(group, "chosen_action_value"),
                             global_value="chosen_action_value", priority="td_error")
        loss_module.make_value_estimator(ValueEstimators.TD0, gamma=self.experiment_config.gamma)
        if not self.has_rnn:  # the loss's state_dict is what BenchMARL's checkpoints hold for the group
            loss_module.episode_returns = _CheckpointedReturns(self._group_returns(group))
        return loss_module, True

    def _group_returns(self, group: str) -> EpisodeReturns:
        return self._returns.setdefault(group, EpisodeReturns(self.experiment_config.gamma))

    def process_batch(self, group: str, batch: TensorDictBase) -> TensorDictBase:
        """BenchMARL's (global reward, done, terminated), then the frames (n_envs, T) -> the
        transitions (M,) whose episodes ended, each with its "discounted_return"; for recurrent
        models the rows (n_envs, T) themselves, with "discounted_return_known" (sequence_returns)."""
        batch = super().process_batch(group, batch)
        if batch.batch_dims == 1:  # a single env's (T,) frames
            batch = batch.unsqueeze(0)
        if self.has_rnn:  # BenchMARL's fixed-length rows stay whole: R where the row holds the episode's end
            return sequence_returns(batch, self.experiment_config.gamma)
        returns = self._group_returns(group)
        released = returns(batch.reshape(batch.batch_size[0], -1) if batch.batch_dims > 2 else batch)
        # BenchMARL samples right after this: from an empty buffer its sample() fails with an IndexError.
        # (batch_size.numel(): TensorDict.numel() is 1 for a batch size of (0,).)
        if released.batch_size.numel() == 0 and len(self.experiment.replay_buffers[group]) == 0:
            n_envs, t = batch.batch_size[0], batch.batch_size[-1]
            raise ValueError(f"{type(self).__name__}: no episode ended in the first iteration's frames ({n_envs} envs x "
                             f"{t} steps), so the replay buffer would be empty: an MLP model's transitions enter it "
                             "when their episode ends. Collect more steps per env each iteration than an episode "
                             "lasts (experiment.off_policy_collected_frames_per_batch / off_policy_n_envs_per_worker "
                             "> the task's max_steps)")
        return released


class _CheckpointedReturns(torch.nn.Module):
    """A group's EpisodeReturns as the extra state of its loss module, so that BenchMARL's
    Experiment.state_dict (which holds each loss's state_dict) saves the pending episodes.

    Restoring (Experiment.reload_from_file, restore_file) loads them, then truncates them: BenchMARL
    does not checkpoint its environments, a restored collector starts them anew, so an episode
    running at the checkpoint never continues. Its transitions enter the buffer in the restored
    run's first iteration, with done at the checkpoint's last step and R over the rewards it
    collected (a truncation); none is lost, and none is glued to another episode's rewards."""

    def __init__(self, returns: EpisodeReturns):
        super().__init__()
        self.returns = returns

    def get_extra_state(self) -> dict:
        return self.returns.state_dict()

    def set_extra_state(self, state: dict) -> None:
        self.returns.load_state_dict(state)
        count = self.returns.truncate_running()
        if count:
            warnings.warn(f"res_core.benchmarl: {count} transitions of episodes running at the checkpoint enter the "
                          "buffer as truncated there (BenchMARL restarts the environments on restore)", stacklevel=2)


class ResQmix(_ResMixin, Qmix):
    """RES-QMIX: BenchMARL's QMIX with RES's target and regularizer (module doc).

    Args:
        res_beta: RES's inverse temperature (the paper's beta).
        res_lambda: the weight of lambda·(Q_tot - R)^2.
        target: "res", or "max" (QMIX with a double-Q max target).
        mixing_embed_dim, delay_value, loss_function: as BenchMARL's Qmix.
    """

    def __init__(self, res_beta: float, res_lambda: float, target: str = "res", **kwargs):
        super().__init__(**kwargs)
        self._res_init(res_beta, res_lambda, target)


class ResVdn(_ResMixin, Vdn):
    """RES-VDN: BenchMARL's VDN with RES's target and regularizer (arguments as ResQmix, no mixer)."""

    def __init__(self, res_beta: float, res_lambda: float, target: str = "res", **kwargs):
        super().__init__(**kwargs)
        self._res_init(res_beta, res_lambda, target)


@dataclass
class ResQmixConfig(QmixConfig):
    """Configuration of `ResQmix`: QMIX's fields plus res_beta, res_lambda and target."""

    res_beta: float = MISSING
    res_lambda: float = MISSING
    target: str = "res"

    @staticmethod
    def associated_class() -> Type[Algorithm]:
        return ResQmix

    @classmethod
    def get_from_yaml(cls, path=None):
        return super().get_from_yaml(path if path is not None else str(CONFIG_DIR / "algorithm" / "resqmix.yaml"))


@dataclass
class ResVdnConfig(VdnConfig):
    """Configuration of `ResVdn`: VDN's fields plus res_beta, res_lambda and target."""

    res_beta: float = MISSING
    res_lambda: float = MISSING
    target: str = "res"

    @staticmethod
    def associated_class() -> Type[Algorithm]:
        return ResVdn

    @classmethod
    def get_from_yaml(cls, path=None):
        return super().get_from_yaml(path if path is not None else str(CONFIG_DIR / "algorithm" / "resvdn.yaml"))


def register() -> None:
    """Registers "resqmix" and "resvdn" with BenchMARL's algorithm registry and hydra's config
    store (done on import; idempotent)."""
    algorithm_config_registry["resqmix"] = ResQmixConfig
    algorithm_config_registry["resvdn"] = ResVdnConfig
    try:
        from hydra.core.config_store import ConfigStore
    except ImportError:  # pragma: no cover - benchmarl depends on hydra-core
        return
    store = ConfigStore.instance()
    store.store(name="resqmix_config", group="algorithm", node=ResQmixConfig)
    store.store(name="resvdn_config", group="algorithm", node=ResVdnConfig)


register()


def main() -> None:
    """`python -m res_core.benchmarl algorithm=resqmix task=vmas/balance ...`: BenchMARL's hydra
    entry point (benchmarl/run.py) with res_core's algorithms on the config path."""
    import hydra
    from benchmarl.hydra_config import load_experiment_from_hydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    @hydra.main(version_base=None, config_path=str(CONFIG_DIR), config_name="config")
    def run(cfg) -> None:
        choices = HydraConfig.get().runtime.choices
        print(f"\nAlgorithm: {choices.algorithm}, Task: {choices.task}\n\nLoaded config:\n\n{OmegaConf.to_yaml(cfg)}")
        experiment = load_experiment_from_hydra(cfg, task_name=choices.task)
        experiment.run()

    run()


if __name__ == "__main__":
    main()
