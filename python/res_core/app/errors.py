"""The experiment app's error types, below every layer that raises them.

The env layer (``res_core.app.envs``), the config layer (``res_core.app.config``) and the loop
all raise these; living here, no lower layer imports an upper one to raise its error. The CLIs
print each as one line and exit 2.
"""
from __future__ import annotations

__all__ = ["ConfigError", "UnservableEnvError", "EnvWarning"]


class ConfigError(ValueError):
    """An invalid configuration; the message lists every problem found."""


class UnservableEnvError(ConfigError):
    """An environment the adapter cannot serve; the message names the env, the agent and what is wrong."""


class EnvWarning(UserWarning):
    """Something about an environment the user should know, that does not stop the run (a fallback
    taken, an env module changed since the run started); the CLIs print it as one line."""
