"""Many runs into one frame; failed and incomplete runs are reported, never mixed in."""

import re

import pandas as pd
import pytest

from evsim.analysis import compare, load_slots, load_sweep, main, regret
from evsim.app import run
from evsim.errors import EvsimError
from evsim.results import IncompleteRunError, load
from tests.conftest import ROOT, TINY, evsim_cli


def _hydra_dir(d, overrides):
    (d / ".hydra").mkdir(parents=True, exist_ok=True)
    (d / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))


@pytest.fixture
def sweep(compose, tmp_path):
    root = tmp_path / "multirun"
    n = 0
    for mech in ("uncontrolled", "lagrangian_mpc"):
        for seed in (0, 1):
            d = root / str(n)
            ov = [f"mechanism={mech}", f"seed={seed}"]
            _hydra_dir(d, ov)
            run(compose(*ov, *TINY), d)
            n += 1
    bad = root / str(n)
    _hydra_dir(bad, ["mechanism=centralised", "seed=0"])
    # a run whose process is gone (killed): no such pid on this host
    import socket
    (bad / "INCOMPLETE").write_text(f"running (pid {2**22 + 7} on host {socket.gethostname()})\n")
    return root


def test_load_sweep_and_compare(sweep):
    frame = load_sweep(sweep)
    assert len(frame) == 5
    assert frame["status"].value_counts().to_dict() == {"complete": 4, "incomplete": 1}
    assert {"mechanism", "seed", "peak_load_kw", "social_welfare_eur"} <= set(frame.columns)
    assert frame.loc[frame["status"] == "incomplete", "peak_load_kw"].isna().all()
    table = compare(frame)
    assert set(table["mechanism"]) == {"uncontrolled", "lagrangian_mpc"}  # the incomplete one is not mixed in
    assert (table["runs"] == 2).all()
    assert "peak_load_kw_mean" in table and "peak_load_kw_std" in table
    slots = load_slots(sweep)
    assert len(slots) == 4 * 16 and slots["run"].nunique() == 4


def test_analysis_cli_reports_incomplete_runs(sweep, capsys):
    code = main([str(sweep)])
    out = capsys.readouterr().out
    assert code == 1  # not every run finished
    assert "INCOMPLETE" in out and "lagrangian_mpc" in out
    assert (sweep / "analysis" / "comparison.csv").is_file()
    assert (sweep / "analysis" / "peak_load_kw.png").is_file()


def test_load_refuses_an_incomplete_run(sweep):
    with pytest.raises(IncompleteRunError):
        load(sweep / "4")


def test_regret_against_the_offline_optimum(compose, tmp_path):
    for m in ("lagrangian_mpc", "offline_optimal", "uncontrolled"):
        cfg = compose(f"mechanism={m}", *TINY)
        run(cfg, tmp_path / m)
        (tmp_path / m / ".hydra").mkdir()
        from omegaconf import OmegaConf
        (tmp_path / m / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    r = regret(tmp_path / "lagrangian_mpc", tmp_path / "offline_optimal")
    assert r["regret_eur"] >= -1e-6 * abs(r["welfare_offline_eur"])
    assert regret(tmp_path / "uncontrolled", tmp_path / "offline_optimal")["regret_eur"] >= r["regret_eur"]
    with pytest.raises(EvsimError, match="not offline_optimal"):
        regret(tmp_path / "offline_optimal", tmp_path / "lagrangian_mpc")


def test_readme_plugin_example_works(compose, tmp_path, monkeypatch):
    """The worked plugin example of the README runs as written."""
    import sys
    import types

    import yaml
    from omegaconf import OmegaConf

    text = (ROOT / "README.md").read_text()
    code = re.search(r"```python\n(# mechanisms/equal_share.py\n.*?)```", text, re.S).group(1)
    yaml_text = re.search(r"```yaml\n(# conf/mechanism/equal_share.yaml\n.*?)```", text, re.S).group(1)
    mod = types.ModuleType("evsim.mechanisms.equal_share")
    exec(compile(code, "equal_share.py", "exec"), mod.__dict__)
    monkeypatch.setitem(sys.modules, "evsim.mechanisms.equal_share", mod)
    cfg = compose(*TINY)
    cfg.mechanism = OmegaConf.create(yaml.safe_load(yaml_text))
    res = run(cfg, tmp_path / "run", write=False)
    assert res.summary["mechanism"] == "equal_share"
    assert res.summary["slots_over_limit"] == 0
    assert res.summary["energy_delivered_kwh"] > 0


@pytest.mark.long
def test_analysis_of_a_folder_of_different_single_runs(tmp_path):
    """Runs with different overrides (and output options) side by side: one table, no crash;
    output.* keys are not study parameters; a key a run did not set groups as its default."""
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT
    short = ["scenario.duration_h=2", "scenario.arrival_window_h=[0,1]", "scenario.dwell_h=[0.5,1]",
             "output.progress=never"]
    for name, extra in (("a", ["output.figures=false"]), ("b", ["mechanism=uncontrolled", "scenario.n_sessions=7"]),
                        ("c", ["scenario.n_sessions=7", "output.ev_slots=false"])):
        res = evsim_cli(*short, *extra, f"hydra.run.dir={tmp_path / name}")
        assert res.returncode == 0, res.stderr
    res = subprocess.run([sys.executable, "-m", "evsim.analysis", str(tmp_path)], cwd=ROOT,
                         env=dict(os.environ, MPLBACKEND="Agg"), capture_output=True, text=True)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
    table = pd.read_csv(tmp_path / "analysis" / "comparison.csv")
    assert not any(c.startswith("output.") for c in table.columns)
    assert sorted(table["scenario.n_sessions"].astype(str)) == ["(default)", "7", "7"]
    assert set(table["mechanism"]) == {"lagrangian_mpc", "uncontrolled"}
    assert (tmp_path / "analysis" / "social_welfare_eur.png").is_file()
