import numpy as np
import pytest

from jaxquad.studies import ziegler_nichols as Z
from jaxquad.control.controllers import PDGains
from jaxquad.simulation.rollout import simulate


def test_growth_and_period_detection_on_known_signals():
    t = np.arange(0, 4, 0.005)
    decaying = np.exp(-t) * np.cos(2 * np.pi * t)
    growing = np.exp(0.5 * t) * np.cos(2 * np.pi * t)
    steady = np.cos(2 * np.pi * t)
    assert Z.oscillation_growth(decaying) < 0.5
    assert Z.oscillation_growth(growing) > 1.5
    assert abs(Z.oscillation_growth(steady) - 1.0) < 0.01
    assert abs(Z._period(steady, 0.005) - 1.0) < 0.02


def test_bisection_finds_the_stability_limit_of_a_sampled_integrator_loop():
    # e_{k+1} = (1 - K dt) e_k: the ultimate gain is 2 / dt and the period 2 dt
    dt = 0.005

    def sim(K):
        return (1.0 - K * dt) ** np.arange(400)

    Ku, Tu = Z._ultimate(sim, 1.0, 4.0 / dt, dt)
    assert abs(Ku - 2.0 / dt) / (2.0 / dt) < 1e-3
    assert abs(Tu - 2 * dt) < 1e-6


@pytest.fixture(scope="module")
def attitude():
    return Z.tune_attitude(iters=20)


def test_cascade_zn_attitude_loops_and_pd_defaults(attitude):
    Ku_r, Tu_r, Ku_t, Tu_t, K_r, K_t = attitude
    # rate loop with the hold and a one-period delay: z^2 - z + K dt = 0, Ku = 1/dt, Tu = 6 dt
    assert abs(Ku_r - 200.0) / 200.0 < 1e-4 and abs(Tu_r - 0.03) < 1e-3  # measured 1.5e-5, 0
    # the angle loop around it: the exact discrete limit is 94.43, and the growth criterion
    # lands 0.2 % above it (measured 94.61); the cycle takes 10 control periods
    assert 94.43 < Ku_t < 1.003 * 94.43 and abs(Tu_t - 0.050) < 1e-3
    # each Ku is a stability boundary: 1 % below it the loop decays, 1 % above it grows ...
    s = Z.loop_sims(K_rate=K_r)
    for sim, Ku in ((s["rate"], Ku_r), (s["att"], Ku_t)):
        assert Z.oscillation_growth(np.asarray(sim(Ku / 1.01))) < 1.0
        assert Z.oscillation_growth(np.asarray(sim(1.01 * Ku))) > 1.0
    # ... and, these loops' growth being monotone in K, any bracket finds the same one
    assert Z._ultimate(s["att"], 10.0, 300.0, 0.005, 20)[0] == pytest.approx(Ku_t, rel=1e-4)
    # the classic PD rule on the angle loop, recorded as kp_a = 7568, kd_a = 147.3
    kp_a, kd_a = Z.classic_pd_from_cascade(K_r, Ku_t, Tu_t)
    assert abs(kp_a - 7568) / 7568 < 1e-3 and abs(kd_a - 147.3) / 147.3 < 1e-3
    # the defaults are tune()'s numbers (rounded: measured 2e-5 apart)
    d = PDGains()
    assert abs(d.kd_a - K_r) / K_r < 1e-4
    assert abs(d.kp_a - K_r * K_t) / (K_r * K_t) < 1e-4


@pytest.fixture(scope="module")
def navigation(attitude):
    K_r, K_t = attitude[4], attitude[5]
    return K_r * K_t, K_r, Z.tune_navigation(K_r * K_t, K_r)


def test_cascade_zn_navigation_loops_on_the_flight_and_pd_defaults(navigation):
    kp_a, kd_a, (Ku_v, Tu_v, Ku_p, Tu_p, K_v, K_p) = navigation
    assert np.isnan(Tu_v) and np.isnan(Tu_p)  # above Ku these loops latch, not oscillate
    assert abs(K_v - Z.ZN_VEL_RULE * Ku_v) < 1e-9 and abs(K_p - Z.ZN_P_RULE * Ku_p) < 1e-9

    def growth(sim, k):
        return Z.oscillation_growth(np.asarray(sim(k)[0]))

    # each Ku is a stability boundary of the flight: 0.1 % below it the speed error decays,
    # 0.1 % above it grows (measured 0.0003 / 1.3 on the velocity loop, 0.47 / 1.3 on the
    # position loop: the latch)
    s = Z.flight_sims(kp_a, kd_a, K_vel=K_v)
    for sim, Ku in ((s["vel"], Ku_v), (s["pos"], Ku_p)):
        assert growth(sim, Ku / 1.001) < 1.0 < growth(sim, 1.001 * Ku)
    # a search started elsewhere finds a boundary too (the first one on its own 2 % grid: the
    # loop has stable islands above it, so not necessarily the same gain)
    Ku, _ = Z._ultimate_flight(s["vel"], 10.0, 200.0, 0.005, 12)
    assert growth(s["vel"], Ku / 1.001) < 1.0 < growth(s["vel"], 1.001 * Ku)
    # the defaults are tune()'s numbers (measured 1e-4 apart; the position search moves by
    # percents with the sixth digit of the attitude gains: the module docstring)
    d = PDGains()
    assert abs(d.kd_n - K_v) / K_v < 0.03
    assert abs(d.kp_n - K_v * K_p) / (K_v * K_p) < 0.03


def test_zn_pd_flies_sim_wind():
    m = simulate("sim-wind", "pd", duration=5.0, integrator="euler", log=False).metrics
    assert not bool(m.failed)
    assert float(m.rmse_m) < 0.2  # measured 11.2 cm (5 s, euler; scored after 2.5 s)


def test_relay_experiment_and_why_the_classic_pd_rule_is_not_used():
    # the relay finds a limit cycle, but its Ku depends on the amplitude: a nonlinear loop
    Ku_small, Tu_small = Z.relay_position(0.02)
    Ku_flight, Tu_flight = Z.relay_position(Z.CLASSIC_RELAY_AMPLITUDE)
    assert 0.2 < Tu_small < Tu_flight < 1.0
    assert Ku_small > 2.0 * Ku_flight > 20.0
    # the recorded relay table's entries at these amplitudes: 52.5, 0.43 s and 20.4, 0.75 s
    assert abs(Ku_small - 52.5) / 52.5 < 0.03 and abs(Tu_small - 0.43) < 0.03
    assert abs(Ku_flight - 20.4) / 20.4 < 0.03 and abs(Tu_flight - 0.75) < 0.03
    kp, kd = Z.classic_pd_from_cascade(2.0, 10.0, 0.4)
    assert kp == pytest.approx(2.0 * 8.0) and kd == pytest.approx(2.0 * (1.0 + 8.0 * 0.05))
    # the classic PD rule at the flight's speed loses the vehicle where the defaults fly
    kp_n, kd_n = Z.classic_pd_from_cascade(PDGains().kd_n, Ku_flight, Tu_flight)
    assert kp_n > 50.0
    # the values `jaxquad compare` flies as its classic-rule row
    assert (round(kp_n, 1), round(kd_n, 1)) == (Z.CLASSIC_PD_NAV["kp_n"], Z.CLASSIC_PD_NAV["kd_n"])
    m = simulate("sim-wind", "pd", gains=PDGains(kp_n=kp_n, kd_n=kd_n), duration=5.0,
                 integrator="euler", log=False).metrics
    assert bool(m.failed)


def test_loop_sims_needs_the_inner_loops_gains():
    """An experiment needs the gains of every loop inside it: one line, not a NameError."""
    from jaxquad.errors import JaxquadError

    with pytest.raises(JaxquadError, match="K_vel needs K_rate and K_att"):
        Z.loop_sims(K_rate=100.0, K_vel=4.0)
    with pytest.raises(JaxquadError, match="K_att needs K_rate"):
        Z.loop_sims(K_att=40.0)
