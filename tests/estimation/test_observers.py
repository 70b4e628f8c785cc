"""Properties of the three observers of the paper, with the designed gains, on seeded
random inputs.  The plant is the translational model the theorems are about (Eq. 16),
simulated at 1 kHz; the observers see it at 50 Hz, as the guard sees telemetry."""

import numpy as np
import pytest

from mavguard.estimation.interval import IntervalObserver, is_metzler
from mavguard.estimation.model import A, B, Reference, VehicleModel
from mavguard.estimation.rao import RAO
from mavguard.estimation.uio import UIO
from sitl_mock.attacks import Bias, Hybrid

from .helpers import GAINS, BatchPointMass, circle

MODEL = VehicleModel()
D = MODEL.D
PLANT_DT, SAMPLE = 0.001, 20  # 1 kHz plant, observers every 20 steps (50 Hz)


def closed_loop(n, seconds, attack=None, dd=None, seed=0):
    """Yield (t, x (n x 6), u_nominal (n x 3), F_a (n x 3)) at 50 Hz for n flights of the
    circle.  attack(t) -> (n x 3) acceleration the attack adds; dd(t) -> (n x 3) AUD."""
    p0, v0, _ = circle(0.0)
    plant = BatchPointMass(np.tile(np.r_[p0, v0], (n, 1)), D)
    zero = np.zeros((n, 3))
    for k in range(int(round(seconds / PLANT_DT)) + 1):
        t = k * PLANT_DT
        p, v, a = circle(t)
        x_d = np.r_[p, v]
        u_nom = (plant.x - x_d) @ MODEL.K.T + a
        fa = attack(t) if attack else zero
        if k % SAMPLE == 0:
            yield t, plant.x.copy(), u_nom, fa
        plant.step(PLANT_DT, u_nom + fa, dd(t) if dd else zero)


def random_aud(n, seconds, rng, lo=-0.8, hi=0.8, switches=6):
    """Piecewise-constant AUD realisations inside [lo, hi] with random switching times."""
    times = np.sort(rng.uniform(0.0, seconds, (n, switches)), axis=1)
    values = rng.uniform(lo, hi, (n, switches + 1, 3))

    def dd(t):
        idx = (times <= t).sum(axis=1)
        return values[np.arange(n), idx]
    return dd


def random_attack(n, rng, onset=1.0):
    """Smooth, large, random attacks along B: steps, ramps and harmonics (m/s^2)."""
    step = rng.uniform(-20, 20, (n, 3))
    ramp = rng.uniform(-5, 5, (n, 3))
    amp, w, ph = rng.uniform(0, 10, (n, 3)), rng.uniform(0.3, 3.0, (n, 3)), rng.uniform(0, 6.3, (n, 3))

    def fa(t):
        if t < onset:
            return np.zeros((n, 3))
        tau = t - onset
        return step + ramp * tau + amp * np.sin(w * tau + ph)
    return fa


# -- designed matrices ---------------------------------------------------------------
def test_designed_matrices_have_the_properties_the_theorems_need():
    g = GAINS
    R, H, L = g["uio"]["R"], g["uio"]["H"], g["uio"]["L"]
    np.testing.assert_allclose(R + H, np.eye(6), atol=1e-12)  # Eq. 19
    np.testing.assert_allclose(R @ B, 0.0, atol=1e-12)  # Eq. 19
    assert np.max(np.linalg.eigvals(R @ A - L).real) < 0  # Eq. 21: Hurwitz
    Psi = g["interval"]["Psi"]
    assert is_metzler(Psi)  # Theorem 2
    assert np.max(np.linalg.eigvals(Psi).real) < 0
    rao = RAO(**g["rao"])
    assert np.max(np.linalg.eigvals(rao.M).real) < 0  # error dynamics of Eq. 30 + adaptive law
    assert np.linalg.matrix_rank(g["rao"]["H1"] @ B) == 3  # matching condition, C = I


# -- Theorem 1 -----------------------------------------------------------------------
def test_uio_error_stays_zero_under_attack_and_leaves_eps_under_aud():
    rng = np.random.default_rng(10)
    n = 20
    fa = random_attack(n, rng)
    uios = [UIO(**GAINS["uio"]) for _ in range(n)]
    worst = 0.0
    for t, x, u, _ in closed_loop(n, 8.0, attack=fa):
        for i, o in enumerate(uios):
            xt = o.step(0.02, x[i]) if t > 0 else (o.reset(x[i]) or o.x_tilde)
            worst = max(worst, float(np.linalg.norm(xt)))
    # Attacks reach x only through B, which R B = 0 masks; what remains is the
    # first-order hold of x between samples (~ a dt^2 / 12 with |a| ~ 40 m/s^2).
    assert worst < 0.01, worst  # a fifth of eps = 0.05 m, against attacks of 20+ m/s^2

    # An AUD with a component outside span(B) (D_p != 0) drives x_tilde away.
    aud = np.array([0.5, 0.3, 0.4])
    uio = UIO(**GAINS["uio"])
    for t, x, u, _ in closed_loop(1, 8.0, dd=lambda t: np.tile(aud if t >= 2.0 else 0 * aud, (1, 1))):
        xt = uio.step(0.02, x[0]) if t > 0 else (uio.reset(x[0]) or uio.x_tilde)
    R, L = GAINS["uio"]["R"], GAINS["uio"]["L"]
    steady = -np.linalg.solve(R @ A - L, R @ D @ aud)  # Eq. 20 at rest
    np.testing.assert_allclose(xt, steady, atol=2e-3)
    assert np.linalg.norm(xt[:3]) > 0.05


# -- Theorem 2 -----------------------------------------------------------------------
def _interval():
    return IntervalObserver(GAINS["interval"]["Psi"], D, MODEL.dd_lower, MODEL.dd_upper,
                            accel_bound=np.full(3, 0.05))


def test_interval_inclusion_holds_for_1000_bounded_aud_realisations():
    rng = np.random.default_rng(11)
    n, seconds = 1000, 6.0
    obs = _interval()
    r_max = -np.inf
    for t, x, u, _ in closed_loop(n, seconds, dd=random_aud(n, seconds, rng)):
        r = obs.step(0.02, x, u) if t > 0 else obs.step(0.0, x, u)
        if t > 0:
            assert np.all(obs.lower <= x + 1e-12) and np.all(x <= obs.upper + 1e-12)
            r_max = max(r_max, float(np.max(r)))
    assert r_max < 0.0


@pytest.mark.parametrize("attack", [Bias(onset=1.0, delta_inf=(5.0, 5.0, -5.0), varpi=(0.6, 0.5, 0.0)),
                                    Hybrid(onset=1.0, delta_inf=(5.0, 5.0, -5.0), varpi=(0.6, 0.5, 0.0))])
def test_interval_inclusion_is_violated_by_the_paper_attacks(attack):
    def fa(t):
        p, v, a = circle(t)
        return MODEL.attack_effect(Reference(p, v, a), *attack.at(t))[None, :]
    obs = _interval()
    first = None
    for t, x, u, _ in closed_loop(1, 3.0, attack=fa):
        r = obs.step(0.02 if t > 0 else 0.0, x, u)
        if first is None and t > 1.0 and np.max(r) > 0:
            first = t
    assert first is not None and first - 1.0 < 0.1, first


# -- Theorem 3 -----------------------------------------------------------------------
def test_rao_estimate_converges_to_the_attack():
    rng = np.random.default_rng(12)
    n = 10
    steps = rng.uniform(-20, 20, (n, 3))
    ramp = rng.uniform(-1, 1, (n, 3))
    fa = lambda t: np.zeros((n, 3)) if t < 1.0 else steps + ramp * (t - 1.0)
    raos = [RAO(**GAINS["rao"]) for _ in range(n)]
    errs = {}
    for t, x, u, f in closed_loop(n, 6.0, attack=fa):
        for i, o in enumerate(raos):
            o.step(0.02 if t > 0 else 0.0, x[i], u[i])
        if t > 0:
            errs[round(t, 2)] = max(np.linalg.norm(o.F_hat - f[i]) for i, o in enumerate(raos))
    # 5 s after the onset the estimate follows attacks of up to 35 m/s^2 (ramping at up to
    # 1.7 m/s^3) to within 0.05 m/s^2: the H-inf bound (about 0.04 from F_a' to e_F)
    # times the ramp, plus the sampling.
    assert errs[6.0] < 0.05, errs[6.0]
    assert max(v for k, v in errs.items() if k >= 2.0) < 0.1


def test_the_engine_runs_the_same_observers_as_the_reference_implementations():
    """The engine stacks the observers into one sampled system; on the point-mass
    configuration (no lag) it must give what the standalone classes give, step by step."""
    from mavguard.estimation.engine import Engine

    from .helpers import POINT_MASS

    from dataclasses import replace

    from mavguard.estimation.validity import ModelError

    # the paper's exact model: without the allowance for the model's own error and the
    # noise estimate, which widen the engine's bounds beyond the reference classes'
    cfg = replace(POINT_MASS.engine_config(GAINS, compensation="none"), model_error=ModelError(),
                  estimate_noise=False)
    engine = Engine(cfg)
    uio, rao = UIO(**GAINS["uio"]), RAO(**GAINS["rao"])
    iv = IntervalObserver(GAINS["interval"]["Psi"], D, MODEL.dd_lower, MODEL.dd_upper,
                          noise_bound=np.zeros(6), accel_bound=cfg.accel_allowance)
    attack = Bias(onset=2.0, delta_inf=(5.0, 5.0, -5.0), varpi=(0.6, 0.5, 0.0))

    def fa(t):
        p, v, a = circle(t)
        return MODEL.attack_effect(Reference(p, v, a), *attack.at(t))[None, :]
    rng = np.random.default_rng(13)
    t_prev = None
    for t, x, u, _ in closed_loop(1, 6.0, attack=fa):
        t = t + (rng.uniform(-0.004, 0.004) if t > 0 else 0.0)  # jittered timestamps
        p, v, a = circle(t)
        ref = Reference(p, v, a)
        out = engine.step(t, x[0, :3], x[0, 3:], ref)
        u_ref = MODEL.control(x[0], ref)
        dt, t_prev = (0.0 if t_prev is None else t - t_prev), t
        if dt <= 0:
            uio.reset(x[0]), iv.reset(x[0]), rao.reset(x[0])
            iv.step(0.0, x[0], u_ref), rao.step(0.0, x[0], u_ref)
            continue
        uio.step(dt, x[0]), iv.step(dt, x[0], u_ref), rao.step(dt, x[0], u_ref)
        np.testing.assert_allclose(out.x_tilde, uio.x_tilde, atol=1e-9)
        np.testing.assert_allclose(out.upper, iv.upper, atol=1e-9)
        np.testing.assert_allclose(out.lower, iv.lower, atol=1e-9)
        np.testing.assert_allclose(out.F_hat, rao.F_hat, atol=1e-7, rtol=1e-9)
