"""Gain laws (eqs. 7/8) and the mode machine of the reference controller."""

from __future__ import annotations

import pytest

from export.errors import GainLawError
from export.runtime.gain_law import GainLaw, GainSchedule
from pipeline.schema import Mode

DT = 0.001


def _run(schedule: GainSchedule, t0: float, t1: float, abnormal: bool | None) -> list[float]:
    out = []
    n = round((t1 - t0) / DT)
    for i in range(n):
        out.append(schedule.update(t0 + i * DT, abnormal))
    return out


def test_adaptive_reaches_two_percent_within_300_ms() -> None:
    law = GainLaw()
    assert law.time_to_fraction(0.02) <= 0.3
    sched = GainSchedule(law)
    _run(sched, 0.0, 1.0, False)
    sigma = _run(sched, 1.0, 1.4, True)
    assert int(sched.mode) == Mode.ADAPTIVE
    first = next(i for i, s in enumerate(sigma) if s <= 0.02) * DT
    assert first <= 0.3
    # Eq. 7 is linear in time from k(t0) = k_max and stops at 0.
    assert sigma[100] == pytest.approx(1.0 - law.alpha * 0.1, abs=1e-9)
    assert min(sigma) == 0.0 and sigma[-1] == 0.0


def test_recovery_is_linear_slow_and_ends_in_normal() -> None:
    law = GainLaw(alpha=4.0, beta=0.4)
    sched = GainSchedule(law)
    _run(sched, 0.0, 0.5, True)  # fully soft
    assert sched.sigma == 0.0
    sigma = _run(sched, 0.5, 3.5, False)
    assert int(sched.mode) == Mode.NORMAL and sched.sigma == 1.0
    # ADAPTIVE holds for release_s after the flag clears, then eq. 8:
    # k = min(k(t0) + beta (t - t0), k_max); takes 1 / beta = 2.5 s from zero.
    hold = round(law.release_s / DT)
    assert max(sigma[:hold]) == 0.0
    assert sigma[hold + 1000] == pytest.approx(0.4, abs=2e-3)
    back = next(i for i, s in enumerate(sigma) if s >= 1.0) * DT
    assert back == pytest.approx(law.release_s + 1.0 / law.beta, abs=0.01)
    assert back >= 5 * law.time_to_fraction(0.0)  # recovery deliberately slower


def test_abnormal_during_recovery_restarts_adaptive_from_current_gain() -> None:
    sched = GainSchedule(GainLaw(alpha=4.0, beta=0.4))
    _run(sched, 0.0, 0.3, True)
    _run(sched, 0.3, 1.5, False)  # release_s 0.2 s, then recover to 0.4
    assert int(sched.mode) == Mode.RECOVERY
    k0 = sched.sigma
    sigma = _run(sched, 1.3, 1.4, True)
    assert int(sched.mode) == Mode.ADAPTIVE
    assert sigma[50] == pytest.approx(k0 - 4.0 * 0.05, abs=1e-6)


def test_without_detector_the_gains_stay_high() -> None:
    sched = GainSchedule()
    sigma = _run(sched, 0.0, 2.0, None)
    assert int(sched.mode) == Mode.NORMAL and set(sigma) == {1.0}


def test_rates_must_be_positive() -> None:
    with pytest.raises(GainLawError, match="alpha"):
        GainLaw(alpha=0.0)


def test_a_flickering_flag_does_not_chatter() -> None:
    """Flag off for less than release_s between on-spells: one ADAPTIVE entry, no RECOVERY."""
    sched = GainSchedule(GainLaw(release_s=0.2))
    t = 0.0
    for _ in range(5):
        _run(sched, t, t + 0.1, True)
        _run(sched, t + 0.1, t + 0.25, False)  # 150 ms off: below release_s
        assert int(sched.mode) == Mode.ADAPTIVE
        t += 0.25
    assert sched.entries == 1
    _run(sched, t, t + 0.3, False)
    assert int(sched.mode) == Mode.RECOVERY
    _run(sched, t + 0.3, t + 0.4, True)
    assert sched.entries == 2


def test_release_must_not_be_negative() -> None:
    with pytest.raises(GainLawError, match="release_s"):
        GainLaw(release_s=-0.1)


def test_release_waits_for_rest_and_backs_off_on_reentry() -> None:
    law = GainLaw(release_s=0.2, rest_speed=0.03, release_backoff=2.0, release_max_s=1.6)
    sched = GainSchedule(law)
    _run(sched, 0.0, 0.1, True)
    # Flag clear but the arm still moves (a person pulls it): no RECOVERY.
    for i in range(500):
        sched.update(0.1 + i * DT, False, 0.2)
    assert int(sched.mode) == Mode.ADAPTIVE
    # At rest: RECOVERY after the 0.2 s hold.
    out = [sched.update(0.6 + i * DT, False, 0.0) for i in range(300)]
    assert int(sched.mode) == Mode.RECOVERY and max(out[:199]) == 0.0
    # Re-entry from RECOVERY: the next hold is 0.4 s, then 0.8 s.
    for hold in (0.4, 0.8):
        t = 2.0 + 10 * hold
        _run(sched, t, t + 0.1, True)
        _run(sched, t + 0.1, t + 0.1 + hold - 0.01, False)
        assert int(sched.mode) == Mode.ADAPTIVE
        _run(sched, t + 0.1 + hold - 0.01, t + 0.1 + hold + 0.02, False)
        assert int(sched.mode) == Mode.RECOVERY
    assert sched.entries == 3
    # Back in NORMAL, the hold is release_s again.
    _run(sched, 20.0, 23.0, False)
    assert int(sched.mode) == Mode.NORMAL
    _run(sched, 23.0, 23.1, True)
    _run(sched, 23.1, 23.31, False)
    assert int(sched.mode) == Mode.RECOVERY
