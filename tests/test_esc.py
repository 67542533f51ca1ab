"""The ESC model: ArduPilot's PWM -> DShot mapping (3D and normal), Eq. 2 speeds, reversal."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rqd.config.vehicle import DShot
from rqd.controllers import dshot
from rqd.drivers.fake.esc import Esc, EscSetup, dshot_value, speed_command

LOW = EscSetup(DShot(forward_band="low"))
HIGH = EscSetup(DShot(forward_band="high"))
widths = st.integers(min_value=0, max_value=3000)


def test_the_3d_mapping_at_its_landmarks() -> None:
    v = [dshot_value(p, reversible=True, armed=True) for p in (1500, 1501, 2000, 1499, 1000)]
    # ArduPilot's offset is DSHOT_ZERO_THROTTLE = 48 (AP_HAL/RCOutput.h)
    assert v == [0, 50, 1047, 1049, 2047]
    # out of range widths clamp to 1000..2000; no pulse sends nothing
    assert dshot_value(2500, reversible=True, armed=True) == 1047
    assert dshot_value(900, reversible=True, armed=True) == 2047
    assert dshot_value(0, reversible=True, armed=True) == 0


def test_normal_mode_landmarks() -> None:
    v = [dshot_value(p, reversible=False, armed=True) for p in (1000, 1001, 1500, 2000)]
    assert v == [0, 50, 1048, 2047]


@given(widths, st.booleans())
def test_disarmed_sends_zero_whatever_the_width(pwm: int, rev: bool) -> None:
    assert dshot_value(pwm, reversible=rev, armed=False) == 0
    assert speed_command(LOW, dshot_value(pwm, reversible=rev, armed=False),
                         reversible=rev) == 0.0


@given(widths)
def test_3d_values_lie_in_a_band_and_1500_is_the_only_stop(pwm: int) -> None:
    v = dshot_value(pwm, reversible=True, armed=True)
    if pwm == 0 or pwm == 1500:
        assert v == 0
    elif min(max(pwm, 1000), 2000) > 1500:
        assert dshot.BAND_LOW[0] <= v <= dshot.BAND_LOW[1]
    else:
        assert dshot.BAND_HIGH[0] <= v <= dshot.BAND_HIGH[1]


@given(st.integers(min_value=1001, max_value=1999))
def test_3d_speed_is_monotonic_away_from_1500(pwm: int) -> None:
    """Further from 1500 us is faster in each direction; above 1500 forward on 'low'."""
    def w(p: int, setup: EscSetup) -> float:
        return speed_command(setup, dshot_value(p, reversible=True, armed=True),
                             reversible=True)
    for setup, up in ((LOW, 1.0), (HIGH, -1.0)):
        here, further = w(pwm, setup), w(pwm + (1 if pwm > 1500 else -1), setup)
        if pwm == 1500:
            assert here == 0.0
            continue
        side = up if pwm > 1500 else -up
        assert here * side >= 0.0
        assert abs(further) >= abs(here) - 1e-9


@given(st.integers(min_value=1500, max_value=2000))
def test_the_two_bands_mirror_each_other(x: int) -> None:
    """1500 + d and 1500 - d are the same speed in opposite directions (to one step)."""
    d = x - 1500
    fwd = speed_command(LOW, dshot_value(1500 + d, reversible=True, armed=True),
                        reversible=True)
    rev = speed_command(LOW, dshot_value(1500 - d, reversible=True, armed=True),
                        reversible=True)
    assert fwd >= 0.0 >= rev
    step = float(dshot.speed_from_dshot(LOW.dshot, 50)) * 2 + 5.0
    assert abs(fwd + rev) <= step


def test_full_3d_band_reaches_eq2_top_speed() -> None:
    top = speed_command(LOW, dshot_value(2000, reversible=True, armed=True), reversible=True)
    assert top == pytest.approx(float(dshot.speed_from_dshot(LOW.dshot, dshot.DSHOT_MAX)),
                                rel=0.01)


def test_mixer_idle_of_1000_us_on_a_3d_output_is_full_reverse() -> None:
    """What the issue warns of: ArduCopter's 1000 us shutdown/idle on a 3D output."""
    w = speed_command(LOW, dshot_value(1000, reversible=True, armed=True), reversible=True)
    assert w < 0.0 and abs(w) > 0.9 * float(dshot.speed_max(LOW.dshot))


def test_1500_on_a_normal_dshot_output_is_half_throttle() -> None:
    w = speed_command(LOW, dshot_value(1500, reversible=False, armed=True), reversible=False)
    assert w == pytest.approx(float(dshot.speed_from_dshot(LOW.dshot, 1048)))
    assert w > 0.4 * float(dshot.speed_max(LOW.dshot))


@given(st.integers(min_value=0, max_value=30))
def test_deadband_stops_the_bottom_of_each_band(steps: int) -> None:
    setup = EscSetup(DShot(), deadband=10)
    for lo in (dshot.BAND_LOW[0], dshot.BAND_HIGH[0]):
        w = speed_command(setup, lo + steps, reversible=True)
        assert (w == 0.0) == (steps < 10)
    # a normal-mode output has no dead band
    assert speed_command(setup, 48 + 5, reversible=False) > 0.0


@given(st.one_of(st.just(0.0), st.floats(min_value=1e-3, max_value=1.0)),
       st.floats(min_value=0.001, max_value=2.0))
def test_reversal_holds_a_stop_for_the_delay(delay: float, dt: float) -> None:
    esc = Esc(EscSetup(DShot(), reversal_delay=delay), reversible=True)
    fwd, rev = dshot_value(1700, reversible=True, armed=True), \
        dshot_value(1300, reversible=True, armed=True)
    assert esc.step(0.0, fwd) > 0.0
    t = 1.0
    assert esc.step(t, rev) == (0.0 if delay > 0 else pytest.approx(
        speed_command(esc.setup, rev, reversible=True)))
    w = esc.step(t + dt, rev)
    assert (w < 0.0) == (dt >= delay)
    if dt < delay:
        assert w == 0.0
        assert esc.step(t + delay, rev) < 0.0
    assert esc.direction == -1


def test_a_stop_long_enough_counts_towards_the_reversal() -> None:
    esc = Esc(EscSetup(DShot(), reversal_delay=0.2), reversible=True)
    assert esc.step(0.0, dshot_value(1700, reversible=True, armed=True)) > 0
    assert esc.step(0.1, 0) == 0.0
    assert esc.step(0.35, dshot_value(1300, reversible=True, armed=True)) < 0


@pytest.mark.parametrize("bad", [-1, 65536])
def test_bad_widths_are_refused_by_name(bad: int) -> None:
    with pytest.raises(ValueError, match="pwm"):
        dshot_value(bad, reversible=True, armed=True)


def test_bad_setup_is_refused() -> None:
    with pytest.raises(ValueError, match="deadband"):
        EscSetup(DShot(), deadband=2000)
    with pytest.raises(ValueError, match="reversal_delay"):
        EscSetup(DShot(), reversal_delay=-1.0)
    with pytest.raises(ValueError, match="DShot value"):
        speed_command(LOW, 3000, reversible=True)
