"""The safety layer: a decentralised control-barrier-function filter between policy and drones."""

from safeswarm.safety.barriers import KIND_NAMES, PEDESTRIAN, STATIC, SafetyConfig, alpha_from_logits
from safeswarm.safety.filter import Filtered, Limits, Sensed, filter_velocity
from safeswarm.safety.qp import QPSolution, solve

__all__ = ["KIND_NAMES", "PEDESTRIAN", "STATIC", "SafetyConfig", "alpha_from_logits", "Filtered", "Limits",
           "Sensed", "filter_velocity", "QPSolution", "solve"]
