"""A trained checkpoint behind the policy protocol: what `geosem eval` and `deploy-sim` drive."""

from model.policy.policy import WAMPolicy

__all__ = ["WAMPolicy"]
