"""evsim's Hydra configs (installed as ``evsim.conf``). Importing it registers the typed schemas
that the YAML files name in their defaults, so that Hydra's compose API finds them whatever was
imported before (``initialize_config_module("evsim.conf")`` imports this package)."""

import evsim.config  # noqa: F401
