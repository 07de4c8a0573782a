"""evsim: an agent-based discrete-event simulator for EV charging markets."""

__version__ = "0.1.0"
