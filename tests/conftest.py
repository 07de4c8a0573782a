import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
ROOT = Path(__file__).resolve().parent.parent
CONF = ROOT / "conf"


@pytest.fixture
def compose():
    """Compose a config through Hydra's compose API, as the CLI does."""
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    import evsim.config  # noqa: F401  (schemas and resolvers)

    def make(*overrides: str):
        with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
            return _compose(config_name="config", overrides=list(overrides))

    return make


# a short paper-like scenario used by fast end-to-end tests
TINY = ["scenario.duration_h=4", "scenario.n_sessions=6", "scenario.arrival_window_h=[0,2]",
        "scenario.dwell_h=[1,2]", "scenario.energy_kwh=[5,15]", "output.figures=false",
        "output.progress=never"]
