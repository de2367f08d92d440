import numpy as np

from jaxquad import ziegler_nichols as Z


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
