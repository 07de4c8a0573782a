"""The Python API, ``evsim.run`` and ``evsim.compose``: the CLI's configs, runs and directories."""

import os
import subprocess
import sys

import pytest

from tests.conftest import TINY, evsim_cli

SHORT = [o for o in TINY if not o.startswith("output.")]


def test_run_writes_what_the_cli_writes(tmp_path):
    """Same overrides through the API and the CLI: byte-identical frames, the same summary apart
    from wall times, a ``.hydra/`` the analysis reads the overrides from, and a short repr."""
    import evsim
    from evsim.analysis import load_sweep
    from evsim.results import FRAMES
    overrides = ["mechanism=lagrangian_mpc", "seed=3", *SHORT, "output.figures=false"]
    res = evsim.run(overrides, run_dir=tmp_path / "api")
    cli = evsim_cli(*overrides, "output.progress=never", f"hydra.run.dir={tmp_path / 'cli'}")
    assert cli.returncode == 0, cli.stderr
    for name in FRAMES:
        if name != "timings":
            assert (tmp_path / "api" / f"{name}.parquet").read_bytes() == (tmp_path / "cli" / f"{name}.parquet"
                                                                            ).read_bytes(), name
    for d in ("api", "cli"):
        assert (tmp_path / d / ".hydra" / "config.yaml").is_file()
    frame = load_sweep(tmp_path).set_index("run")
    assert frame.loc["api", "seed"] == frame.loc["cli", "seed"] == 3
    assert frame.loc["api", "mechanism"] == "lagrangian_mpc"
    assert frame.loc["api", "social_welfare_eur"] == frame.loc["cli", "social_welfare_eur"]
    text = repr(res)
    assert len(text) < 400 and "lagrangian_mpc on paper" in text and "no slot over a limit" in text
    assert res.run_dir == tmp_path / "api"


def test_compose_and_run_in_a_fresh_interpreter_have_no_import_order_trap(tmp_path):
    """A notebook's first cell: ``import evsim`` and nothing else; Hydra's own compose of evsim's
    configs works too, whatever was imported first."""
    code = (f"import evsim\n"
            f"cfg = evsim.compose(['scenario=acn_jpl', 'mechanism=llf'])\n"
            f"assert cfg.scenario._target_.endswith('AcnSource')\n"
            f"assert cfg.mechanism._target_.endswith('LeastLaxityFirst')\n"
            f"res = evsim.run({[*SHORT, 'output.figures=false']!r}, run_dir={str(tmp_path / 'r')!r})\n"
            f"print(res.summary['energy_delivered_kwh'])\n"
            f"from hydra import compose, initialize_config_module\n"
            f"with initialize_config_module(config_module='evsim.conf', version_base='1.3'):\n"
            f"    assert compose('config', overrides=['scenario=trace']).scenario.name\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, MPLBACKEND="Agg"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert float(r.stdout.strip()) > 0


def test_api_errors_are_evsims_and_name_the_run_dir(tmp_path):
    import evsim
    from evsim.errors import ConfigError
    with pytest.raises(ConfigError, match=r"scenario.n_sesions is not a known key \(did you mean scenario.n_sessions"):
        evsim.compose(["scenario.n_sesions=3"])
    with pytest.raises(ConfigError, match=r"mechanism='llff' is invalid: allowed: .*\(did you mean llf\?\)"):
        evsim.run(["mechanism=llff"], run_dir=tmp_path / "x")
    assert not (tmp_path / "x").exists()
    evsim.run([*SHORT, "output.figures=false"], run_dir=tmp_path / "done")
    before = sorted(p.name for p in (tmp_path / "done").iterdir())
    with pytest.raises(ConfigError, match=r"^run_dir='.*done' is invalid: it already holds a run"):
        evsim.run([*SHORT, "seed=4"], run_dir=tmp_path / "done")
    assert sorted(p.name for p in (tmp_path / "done").iterdir()) == before


@pytest.mark.long
def test_a_study_preset_through_the_api(tmp_path):
    import evsim
    res = evsim.run(["+experiment=paper_figures", "scenario.duration_h=4", "scenario.arrival_window_h=[0,2]",
                     "scenario.dwell_h=[1,2]", "scenario.n_sessions=8", "experiment.rho_sweep=[1.0]",
                     "experiment.energy_scale_sweep=[1.0]", "experiment.real_day.duration_h=8",
                     "experiment.real_day.mechanisms=[uncontrolled]", "output.progress=never"],
                    run_dir=tmp_path / "study")
    assert res.summary["experiment"] == "paper_figures"
    assert (tmp_path / "study" / "paper_reproduction.md").is_file()
    assert not (tmp_path / "study" / "INCOMPLETE").exists()
