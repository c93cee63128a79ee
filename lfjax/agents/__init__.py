"""Agents as plug-ins: each is an :class:`~lfjax.agents.base.Agent` record."""

from __future__ import annotations

from lfjax.agents.base import Agent, UpdateMetrics
from lfjax.agents.dqn import make_dqn_agent
from lfjax.agents.lf import make_lf_agent, net_spec, num_params


def make_agent(cfg, env_spec) -> Agent:
    """The agent ``cfg.agent`` for an env (``lfjax.envs.EnvSpec``)."""
    if cfg.agent in ("lf", "ad"):
        return make_lf_agent(cfg, env_spec.obs_dim, env_spec.num_actions)
    lf_params = num_params(net_spec(cfg, env_spec.obs_dim, env_spec.num_actions))
    return make_dqn_agent(cfg, env_spec.obs_dim, env_spec.obs_shape, env_spec.num_actions, lf_params)


__all__ = ["Agent", "UpdateMetrics", "make_agent"]
