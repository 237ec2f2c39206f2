import numpy as np
import pytest

from controller.backends import make_backend
from pide.delay import DelayDomainError, DelayProfile
from pide.expr import Expression
from pide.scenario import ScenarioError, load_scenario

from conftest import make_scenario


@pytest.mark.parametrize("tau, fragment", [
    ("0.5 - s", "tau(s) > 0 fails at s = "),                  # tau <= 0 near s = 1
    ("0.15 + 2*(s-0.5)**2", "tau'(s) < 1 where tau(s) < s fails"),  # tau < s and tau' >= 1 there
    ("0.5*exp(-1.6*s) + 0*log(s-2)", "not finite"),            # NaN everywhere
])
def test_tau_outside_D_is_rejected_with_the_condition_and_where(tau, fragment):
    with pytest.raises(ScenarioError) as exc:
        make_scenario(tau)
    assert fragment in str(exc.value)


def test_tau_prime_violation_reports_the_point():
    with pytest.raises(DelayDomainError) as exc:
        DelayProfile.from_callable(Expression("0.15 + 2*(s-0.5)**2"))
    # g = s - tau > 0 around s = 0.5; tau' = 4 (s - 0.5) >= 1 from s = 0.75, where g(0.75) = 0.475 > 0
    s_bad = float(str(exc.value).split("at s = ")[1].split()[0])
    assert 0.749 <= s_bad <= 0.752


def test_c_of_one_must_vanish():
    with pytest.raises(ScenarioError, match=r"c\(1\) = 0 is required"):
        make_scenario("0.5*exp(-1.6*s)", c="20*(1.1-s)")


def test_cfl_is_checked_not_silently_unstable():
    with pytest.raises(ScenarioError, match="breaks CFL"):
        load_scenario("paper-d2", n=40, dt=0.005)
    # without an explicit dt the step is chosen to meet CFL: D2 tau_min = 0.101 at n = 40
    sc = load_scenario("paper-d2", n=40)
    ds = 1 / 40
    assert sc.plant_dt() <= ds * sc.problem.profile.tau_min
    assert sc.substeps() == 2


def test_classification_and_q_star():
    d1 = load_scenario("paper-d1")
    d2 = load_scenario("paper-d2")
    assert d1.domain == "D1" and d2.domain == "D2"
    p = d2.problem.profile
    assert p.tau(np.array([p.q_star]))[0] == pytest.approx(p.q_star, abs=1e-12)
    assert p.gbar == pytest.approx(1 - 0.5 * np.exp(-1.6), abs=1e-12)
    sig = np.linspace(0, p.gbar, 9)
    np.testing.assert_allclose(p.g(p.g_inverse(sig)), sig, atol=1e-12)


def test_backend_rejects_malformed_and_out_of_domain_input():
    b = make_backend("exact", n=20)
    s = np.linspace(0, 1, 21)
    tau = 0.5 * np.exp(-1.6 * s)
    x = np.ones(21)
    u = np.zeros((21, 21))
    with pytest.raises(ValueError, match=r"x: expected shape \(21,\)"):
        b.control(tau, np.ones(20), u)
    bad = x.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match=r"x: non-finite value nan at index \(3,\)"):
        b.control(tau, bad, u)
    with pytest.raises(ValueError, match=r"tau\(s\) > 0 fails"):
        b.control(tau - 0.2, x, u)
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("nope")


def test_scenario_file_round_trip(tmp_path):
    sc = load_scenario("paper-d2")
    d = sc.to_dict()
    assert d["functions"]["f"] == "5*cos(2*pi*s) + 5*sin(2*pi*q)"
    path = tmp_path / "custom.toml"
    path.write_text('name = "custom"\n[functions]\nc = "20*(1-s)"\nf = "5*cos(2*pi*q) + 5*sin(2*pi*s)"\n'
                    'tau = "0.6*exp(-s)"\nx0 = "s"\n[grid]\nn = 10\n[time]\nT = 2.0\ncontrol_period = 0.01\n')
    c = load_scenario(path)
    assert (c.name, c.n, c.T, c.domain, c.steps) == ("custom", 10, 2.0, "D2", 200)
    bad = tmp_path / "bad.toml"
    bad.write_text('[functions]\nc = "20*(1-s)"\nf = "1"\ntau = "2"\n')
    with pytest.raises(ScenarioError, match=r"missing \['x0'\]"):
        load_scenario(bad)
