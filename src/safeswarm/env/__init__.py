"""The landing environment: observations, the paper's reward, episode metrics."""

from safeswarm.env.landing_env import LandingEnv, Observation, StepInfo

__all__ = ["LandingEnv", "Observation", "StepInfo"]
