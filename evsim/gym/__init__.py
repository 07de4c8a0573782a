"""evsim's market for learning agents: a Gymnasium environment and ``mechanism=policy``.

- `evsim.gym.env.EvsimEnv` (needs the ``gym`` extra, ``pip install 'evsim[gym]'``), registered
  as ``evsim/Evsim-v0`` when this package is imported: ``gymnasium.make("evsim/Evsim-v0",
  overrides=[...], action="prices")``;
- `evsim.gym.policy.PolicyMechanism`: any policy as a mechanism of the CLI
  (``python -m evsim mechanism=policy mechanism.policy=...``), no Gymnasium needed;
- `evsim.gym.observation` and `evsim.gym.actions`: what a policy is shown and how it acts,
  shared by both. docs/gym.md is the manual.
"""

from __future__ import annotations

import importlib.util

ENV_ID = "evsim/Evsim-v0"

__all__ = ["ENV_ID"]

if importlib.util.find_spec("gymnasium") is not None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="evsim.gym.env:EvsimEnv")
