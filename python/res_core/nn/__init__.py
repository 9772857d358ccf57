"""Networks of the RES learners: the DRQN agent and the QMIX / VDN mixers (PyMARL architecture)."""
from .agent import DrqnActor, RNNAgent
from .mixers import QMixer, VDNMixer

__all__ = ["DrqnActor", "RNNAgent", "QMixer", "VDNMixer"]
