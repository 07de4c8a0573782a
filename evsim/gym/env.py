"""`EvsimEnv`: evsim's market as a Gymnasium environment, one step per market slot.

The environment is a run of ``python -m evsim`` with the mechanism replaced by the agent: the
same composed config (scenario, network, storage, information model, comms, seed), the same
SimPy world, and at each slot boundary the world's market clock waits (a SimPy event) until
the agent has acted. ``results()`` gives the episode's frames and summary, as a run writes them
(``results().write(dir)``). Observations and actions are `evsim.gym.observation`'s and
`evsim.gym.actions`'; docs/gym.md shows them.

The reward of a step is the welfare of its slot in euros, the summary's terms: the EVs'
utility less the DSO's cost and the storage's penalty, less ``pi`` times the energy unmet of
the sessions that ended in the slot (and, at the episode's last step, of every session left),
so that an episode's rewards add up to its ``social_welfare_eur``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import simpy
from gymnasium import spaces
from omegaconf import DictConfig

from evsim.app import assemble, make_mechanism, make_world
from evsim.config import validate
from evsim.gym.actions import Actuator
from evsim.gym.observation import Observer
from evsim.gym.policy import Interface
from evsim.market import SlotDecision, SlotProblem
from evsim.recorder import unmet_kwh
from evsim.results import Results
from evsim.scenario import Scenario
from evsim.status import ended
from evsim.world import World

__all__ = ["EvsimEnv"]

class _Agent:
    """The mechanism of the environment's world: the action the agent gave, applied."""

    name = "policy"

    def __init__(self, interface: Interface, market):
        self.interface, self.market = interface, market
        self.observer: Observer | None = None
        self.actuator: Actuator | None = None
        self.action: np.ndarray | None = None

    def prepare(self, scenario: Scenario) -> None:
        self.observer, self.actuator = self.interface.build(scenario, self.market)

    def clear(self, problem: SlotProblem) -> SlotDecision:
        if self.actuator is None or self.action is None:
            raise RuntimeError("the environment's world cleared a slot before the agent acted")
        return self.actuator.decide(problem, self.action)


class EvsimEnv(gymnasium.Env):
    """An evsim run as a Gymnasium environment (see the module docstring).

    Parameters
    ----------
    overrides : Hydra overrides, as on the command line (``["scenario=acn_caltech", "network=acn_caltech"]``)
    config : a composed config instead (`evsim.compose`)
    config_dir : a folder of the user's own YAML files (as ``--config-dir``)
    action : ``prices``, ``price_offset`` or ``setpoints`` (`evsim.gym.actions`)
    price_slots : ``full`` (a price per slot of the horizon) or ``next`` (one price)
    horizon_h : the price horizon shown and priced [h] (default the information model's
        ``horizon_h``, else 24), at most the run
    per_ev : the observation is ``{"market": Box, "evs": Box(max_evs, 6)}`` with the per-EV table
    max_evs : the per-EV rows and setpoints (default the most EVs plugged in at once)
    price_range_c_per_kwh : the ``prices`` action's bounds (default ``[-pi, pi]``)
    max_offset_c_per_kwh : the ``price_offset`` action's bound
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012  (Gymnasium's attribute)

    def __init__(self, overrides: Sequence[str] = (), *, config: DictConfig | None = None,
                 config_dir: str | Path | None = None, action: str = "prices", price_slots: str = "full",
                 horizon_h: float | None = None, per_ev: bool = False, max_evs: int | None = None,
                 price_range_c_per_kwh: tuple[float, float] | None = None, max_offset_c_per_kwh: float = 20.0):
        from evsim.api import compose, without_hydra

        self.cfg = validate(without_hydra(compose(list(overrides), config_dir=config_dir) if config is None
                                          else config))
        if horizon_h is None:
            horizon_h = float(self.cfg.information.get("horizon_h", 24.0))
        self.interface = Interface(action=action, price_slots=price_slots, horizon_h=horizon_h, per_ev=per_ev,
                                   max_evs=max_evs, price_range_c_per_kwh=price_range_c_per_kwh,
                                   max_offset_c_per_kwh=max_offset_c_per_kwh)
        market = make_mechanism(self.cfg.mechanism) if self.interface.action == "price_offset" else None
        self._agent = _Agent(self.interface, market)
        self.seed_default = int(self.cfg.seed)
        # the spaces, from the configured seed's scenario (its sizes do not depend on the seed)
        self.world: World | None = self._world(self.seed_default)
        self.observer, self.actuator = self._prepared(self.world.sc)
        shape = self.observer.shape
        self.observation_space = (spaces.Box(-np.inf, np.inf, shape, dtype=np.float32) if isinstance(shape, tuple)
                                  else spaces.Dict({key: spaces.Box(-np.inf, np.inf, part, dtype=np.float32)
                                                    for key, part in shape.items()}))
        lo, hi = self.actuator.bounds
        self.action_space = spaces.Box(lo, hi, dtype=np.float32)
        self._fresh = True  # the world built for the spaces serves the first episode of the default seed
        self.problem: SlotProblem | None = None  # the slot the agent acts on (what the market is told)
        self.episode_seed = self.seed_default
        self._go: simpy.Event | None = None
        self._ready: simpy.Event | None = None
        self._done = True
        self._settled = np.zeros(0, dtype=bool)
        self._episodes = 0

    # ------------------------------------------------------------------ the world
    def _prepared(self, scenario: Scenario | None = None) -> tuple[Observer, Actuator]:
        """The agent's observer and actuator (prepared for ``scenario`` first, if given)."""
        if scenario is not None:
            self._agent.prepare(scenario)
        observer, actuator = self._agent.observer, self._agent.actuator
        if observer is None or actuator is None:
            raise RuntimeError("the agent's mechanism was not prepared for the episode's scenario")
        return observer, actuator

    def _world(self, seed: int) -> World:
        world = make_world(self.cfg, seed=seed, mechanism=self._agent)
        world.before_clear = self._turn
        return world

    def _turn(self, problem: SlotProblem) -> simpy.Event:
        """The world's clock at a slot boundary: it waits for the agent's action."""
        self.problem = problem
        assert self.world is not None and self._ready is not None
        self._go = self.world.env.event()
        self._ready.succeed()
        return self._go

    def _advance(self) -> None:
        """Run the world until the agent's next turn or the run's end."""
        world = self.world
        assert world is not None and world.clock is not None
        self._ready = world.env.event()
        world.env.run(until=simpy.AnyOf(world.env, [self._ready, world.clock]))
        if not self._ready.triggered:  # the clock ended: the run is over
            self._done = True
            self.problem = None

    # ------------------------------------------------------------------ Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode: the scenario drawn with ``seed`` (the first episode: the config's seed;
        later ones without a seed: drawn from the environment's generator)."""
        first = self._episodes == 0
        self._episodes += 1
        super().reset(seed=seed if seed is not None else (self.seed_default if first else None))
        if seed is not None:
            episode_seed = int(seed)
        elif first:
            episode_seed = self.seed_default
        else:
            episode_seed = int(self.np_random.integers(2**31 - 1))
        if not (self._fresh and episode_seed == self.seed_default):
            self.world = self._world(episode_seed)
        self._fresh = False
        self.episode_seed = episode_seed
        world = self.world
        assert world is not None
        self._settled = np.zeros(world.sc.n_sessions, dtype=bool)
        self._done = False
        self._agent.action = None
        world.start()  # (it prepares the agent for this episode's scenario)
        self.observer, self.actuator = self._prepared()
        self._advance()
        return self._observation(), {"slot": 0, "seed": episode_seed}

    def step(self, action):
        if self._done or self.world is None or self._go is None or self.problem is None:
            raise RuntimeError("step() with no episode running: call reset() first")
        assert self.actuator is not None
        self._agent.action = self.actuator.check(action)
        k = self.problem.slot
        self._go.succeed()
        self._advance()
        reward, info = self._slot(k)
        return self._observation(), reward, self._done, False, info

    # ------------------------------------------------------------------ what a step returns
    def _observation(self):
        assert self.observer is not None
        return self.observer.final() if self.problem is None else self.observer.observe(self.problem)

    def _slot(self, k: int) -> tuple[float, dict]:
        world = self.world
        assert world is not None
        rec = world.rec
        s = rec.s
        welfare_c = s["utility_c"][k] - s["dso_cost_c"][k] - s["storage_penalty_c"][k]
        new = ~self._settled if self._done else ended(world.status) & ~self._settled
        self._settled |= new
        unmet = float(unmet_kwh(world.request[new], world.delivered[new]).sum())
        welfare_c -= world.sc.pi_c_per_kwh * unmet
        info = {"slot": k, "load_kw": float(s["load_kw"][k]), "price_c_per_kwh": float(s["price_c_per_kwh"][k]),
                "over_limit": bool(rec.sb["over_limit"][k]), "unmet_kwh": unmet,
                "rounds": int(rec.si["iterations"][k]), "welfare_eur": float(welfare_c) / 100.0}
        return float(welfare_c) / 100.0, info

    def results(self) -> Results:
        """The episode's frames and summary so far, as a run of the CLI has them (complete once
        the episode has ended)."""
        world = self.world
        if world is None:
            raise RuntimeError("results() before the first episode: call reset() first")
        world.finish_sessions()
        return assemble(world.rec, world.sc, self._agent, self.episode_seed, partial=not self._done)
