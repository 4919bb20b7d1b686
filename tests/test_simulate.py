import math
from pathlib import Path

import pytest

from zenform.experiments.errors import ConfigError
from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import law_params, run_sim

FIG2 = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "paper_fig2.toml"


def test_the_formed_swarm_moves_at_v0_along_its_agreed_heading():
    # Definition 2.1's last clause: the lattice travels at v0 along psi-bar.
    summary = run_sim(load_config(FIG2), None)
    assert summary["formed"]
    psi = summary["psi"]
    assert max(psi) - min(psi) < 1e-9
    vx, vy = summary["formation_velocity"]
    assert summary["formation_speed"] == pytest.approx(0.2, rel=0.02)
    heading = math.atan2(vy, vx)
    assert abs(heading - psi[0]) < 0.05


def test_tolerances_of_the_detector_scale_with_s1():
    p = law_params(load_config(FIG2, ["params.s1=2.0", "params.r=4.0"]))
    assert p.settle_tol == pytest.approx(0.004)
    assert p.cross_tol == pytest.approx(0.2)
    assert p.n == 14


def test_lockstep_refuses_clock_settings_it_has_no_clocks_for():
    with pytest.raises(ConfigError) as info:
        load_config(FIG2, ["clocks.phase=random"])  # paper_fig2 is lockstep
    assert info.value.key == "clocks.phase"
    assert "async" in str(info.value)
