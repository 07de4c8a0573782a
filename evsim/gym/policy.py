"""``mechanism=policy``: a policy, a function from an observation to an action, run as an
ordinary mechanism, with the same outputs as any run.

The policy sees the slot as `evsim.gym.observation.Observer` shows it and answers in one of
the action modes of `evsim.gym.actions`; the same `Interface` builds both for the Gymnasium
environment (`evsim.gym.env.EvsimEnv`), so a policy trained there runs here unchanged.

``policy`` is a callable, or a string: the path of a saved Stable-Baselines3 model (``.zip``,
loaded by ``sb3_algorithm``'s class and asked for its deterministic action), or an object to
import, ``package.module:name`` (a class is instantiated without arguments). A policy that has
a ``see(problem)`` method is shown the slot's whole `SlotProblem` before it acts, as an
expert with the market's full information is (`MechanismPrices`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evsim.errors import ConfigError
from evsim.formulation import horizon_slots
from evsim.gym.actions import ActionMode, Actuator, PriceSlots, _choice
from evsim.gym.observation import Observer, max_evs_of
from evsim.market import Mechanism, SlotDecision, SlotProblem
from evsim.scenario import Scenario

__all__ = ["LAGRANGIAN_MPC", "Interface", "MechanismPrices", "PolicyMechanism", "load_mechanism", "load_policy"]

LAGRANGIAN_MPC = "evsim.mechanisms.lagrangian_mpc.LagrangianMPC"  # the default market (a plugin: named, not imported)


def load_mechanism(spec: Mechanism | str, key: str) -> Mechanism:
    """A mechanism, or one made from the dotted path of its class with its default parameters."""
    if not isinstance(spec, str):
        if not isinstance(spec, Mechanism):
            raise ConfigError(f"{key}={spec!r} is invalid: a mechanism (name, clear) or the dotted path of its class")
        return spec
    from hydra.utils import get_class
    try:
        return get_class(spec)()
    except Exception as exc:
        raise ConfigError(f"{key}={spec!r} is invalid: {str(exc).splitlines()[0]}") from None


@dataclass(frozen=True)
class Interface:
    """How a policy meets the market: what it is shown and how it acts (the parameters of
    `Observer` and `Actuator`; ``horizon_h``: the price horizon shown and, with
    ``price_slots=full``, priced, at most the run; ``max_evs``: default the most EVs plugged in
    at once)."""

    action: ActionMode | str = ActionMode.PRICES
    price_slots: PriceSlots | str = PriceSlots.FULL
    horizon_h: float = 24.0
    per_ev: bool = False
    max_evs: int | None = None
    price_range_c_per_kwh: tuple[float, float] | None = None
    max_offset_c_per_kwh: float = 20.0
    where: str = ""  # the parameters' prefix in error messages ("mechanism." for the mechanism's)

    def __post_init__(self) -> None:
        w = self.where
        object.__setattr__(self, "action", _choice(ActionMode, self.action, w + "action"))
        object.__setattr__(self, "price_slots", _choice(PriceSlots, self.price_slots, w + "price_slots"))
        if isinstance(self.horizon_h, bool) or not isinstance(self.horizon_h, (int, float)) or not self.horizon_h > 0:
            raise ConfigError(f"{w}horizon_h={self.horizon_h!r} is invalid: a number of hours > 0")
        if self.max_evs is not None and (isinstance(self.max_evs, bool) or not isinstance(self.max_evs, int)
                                         or self.max_evs < 1):
            raise ConfigError(f"{w}max_evs={self.max_evs!r} is invalid: an integer >= 1, or null "
                              "(the most EVs plugged in at once)")
        if self.price_range_c_per_kwh is not None:
            object.__setattr__(self, "price_range_c_per_kwh", tuple(float(x) for x in self.price_range_c_per_kwh))

    def build(self, scenario: Scenario, market: Mechanism | None = None) -> tuple[Observer, Actuator]:
        """The observer and the actuator of one run's scenario (``market``: the mechanism whose
        prices ``price_offset`` shifts)."""
        H = min(horizon_slots(float(self.horizon_h), scenario.dt_min), scenario.n_slots)
        max_evs = self.max_evs if self.max_evs is not None else max_evs_of(scenario)
        observer = Observer(scenario, horizon_slots=H, max_evs=max_evs, per_ev=self.per_ev)
        actuator = Actuator(scenario, self.action, horizon_slots=H, max_evs=max_evs, price_slots=self.price_slots,
                            price_range_c_per_kwh=self.price_range_c_per_kwh,
                            max_offset_c_per_kwh=self.max_offset_c_per_kwh, market=market, where=self.where)
        return observer, actuator


class _Sb3Policy:
    """A saved Stable-Baselines3 model's deterministic action."""

    def __init__(self, path: Path, algorithm: str):
        try:
            import stable_baselines3
        except ImportError:
            raise ConfigError(f"mechanism.policy={str(path)!r} is a Stable-Baselines3 model: install "
                              "stable-baselines3 (pip install 'evsim[rl]')") from None
        cls = getattr(stable_baselines3, algorithm, None)
        if cls is None:
            raise ConfigError(f"mechanism.sb3_algorithm={algorithm!r} is invalid: not a Stable-Baselines3 "
                              "algorithm (PPO, SAC, TD3, A2C, DDPG)")
        self.model = cls.load(str(path), device="cpu")
        self.observation_space, self.action_space = self.model.observation_space, self.model.action_space

    def __call__(self, obs):
        action, _ = self.model.predict(obs, deterministic=True)
        return action


def load_policy(spec: str | Callable, *, sb3_algorithm: str = "PPO") -> Callable:
    """The policy that ``spec`` names (see the module docstring)."""
    if callable(spec):
        return spec
    if not isinstance(spec, str) or not spec:
        raise ConfigError(f"mechanism.policy={spec!r} is invalid: a callable, 'package.module:name' or the "
                          "path of a saved Stable-Baselines3 model (.zip)")
    path = Path(spec).expanduser()
    if spec.endswith(".zip") or path.is_file():
        if not path.is_file():
            raise ConfigError(f"mechanism.policy={spec!r} is invalid: no such file")
        return _Sb3Policy(path, sb3_algorithm)
    module, _, name = spec.partition(":") if ":" in spec else spec.rpartition(".")
    try:
        obj: Any = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ConfigError(f"mechanism.policy={spec!r} is invalid: {exc}") from None
    if isinstance(obj, type):
        obj = obj()
    if not callable(obj):
        raise ConfigError(f"mechanism.policy={spec!r} is invalid: {type(obj).__name__} is not callable")
    return obj


def _shape_of(space) -> Any:
    spaces = getattr(space, "spaces", None)
    if isinstance(spaces, dict):
        return {key: tuple(sub.shape) for key, sub in spaces.items()}
    return tuple(space.shape)


class PolicyMechanism:
    """A policy run as a mechanism (see the module docstring; the other parameters are `Interface`'s).

    Parameters
    ----------
    policy : a callable ``obs -> action`` or a string naming one
    sb3_algorithm : the Stable-Baselines3 class of a saved model (default PPO)
    market : the mechanism whose prices the ``price_offset`` action shifts, or the dotted path of
        its class (default lagrangian_mpc's)
    """

    name = "policy"

    def __init__(self, policy: str | Callable, action: str = "prices", price_slots: str = "full",
                 horizon_h: float = 24.0, per_ev: bool = False, max_evs: int | None = None,
                 price_range_c_per_kwh: tuple[float, float] | None = None, max_offset_c_per_kwh: float = 20.0,
                 sb3_algorithm: str = "PPO", market: Mechanism | str = LAGRANGIAN_MPC):
        self.interface = Interface(action=action, price_slots=price_slots, horizon_h=horizon_h, per_ev=per_ev,
                                   max_evs=max_evs, price_range_c_per_kwh=price_range_c_per_kwh,
                                   max_offset_c_per_kwh=max_offset_c_per_kwh, where="mechanism.")
        self.policy = load_policy(policy, sb3_algorithm=sb3_algorithm)
        offsets = self.interface.action is ActionMode.PRICE_OFFSET
        self.market = load_mechanism(market, "mechanism.market") if offsets else None
        self.observer: Observer | None = None
        self.actuator: Actuator | None = None

    def prepare(self, scenario: Scenario) -> None:
        """Build the observation and the action for the run's scenario; a saved model whose
        spaces do not match them is a `ConfigError` naming both shapes."""
        self.observer, self.actuator = self.interface.build(scenario, self.market)
        space = getattr(self.policy, "observation_space", None)
        if space is not None and _shape_of(space) != self.observer.shape:
            raise ConfigError(f"mechanism.policy: the model observes {_shape_of(space)}, this run shows "
                              f"{self.observer.shape} (the scenario, horizon_h, per_ev or max_evs differ from its "
                              "training)")
        space = getattr(self.policy, "action_space", None)
        if space is not None and tuple(space.shape) != self.actuator.bounds[0].shape:
            raise ConfigError(f"mechanism.policy: the model acts with shape {tuple(space.shape)}, the action "
                              f"{self.interface.action} here has {self.actuator.bounds[0].shape}")

    def clear(self, problem: SlotProblem) -> SlotDecision:
        if self.observer is None or self.actuator is None:
            raise RuntimeError("PolicyMechanism.clear before prepare(scenario): the world calls prepare first")
        see = getattr(self.policy, "see", None)
        if callable(see):
            see(problem)
        action = self.policy(self.observer.observe(problem))
        try:
            return self.actuator.decide(problem, action)
        except ValueError as exc:
            raise ConfigError(f"mechanism.policy: slot {problem.slot}: {exc}") from None


class MechanismPrices:
    """An expert for the ``prices`` action: a mechanism's clearing prices on the slot's own
    problem (lagrangian_mpc's by default), which it is shown before it acts (``see``). Its prices
    answered by the agents are that mechanism's decision, within the agents' tolerances: a
    baseline and a teacher (imitation learning) for learned pricing policies."""

    def __init__(self, mechanism: Mechanism | str = LAGRANGIAN_MPC):
        self.mechanism = load_mechanism(mechanism, "MechanismPrices.mechanism")
        self._problem: SlotProblem | None = None

    def see(self, problem: SlotProblem) -> None:
        self._problem = problem

    def __call__(self, obs) -> np.ndarray:
        if self._problem is None:
            raise RuntimeError("MechanismPrices acts on the problem it was shown: call see(problem) first")
        return np.asarray(self.mechanism.clear(self._problem).price_c_per_kwh, dtype=np.float64)
