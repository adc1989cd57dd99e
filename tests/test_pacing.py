"""`companion.pacing.Pacer`: the bus reader keeps to its share of the time only while a fish plans."""

import time

import pytest

from companion.pacing import Pacer


class Clock:
    def __init__(self):
        self.t, self.slept = 0.0, []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += s


def reader(clock: Clock, pacer: Pacer, busy_s: float, n: int) -> None:
    for _ in range(n):
        clock.t += busy_s
        pacer.charge(busy_s)


def test_a_flood_is_paced_to_its_share_only_while_a_fish_plans():
    clock = Clock()
    p = Pacer(share=0.2, slice_s=0.002, clock=clock, sleep=clock.sleep)
    reader(clock, p, 0.001, 10)
    assert clock.slept == []  # nobody plans: the bus is read at full speed
    with p.planning():
        reader(clock, p, 0.001, 4)
        # 2 ms of reading in 2 ms: it waits 8 ms, to 20 % of the 10 ms; then again
        assert clock.slept == [pytest.approx(0.008)] * 2
        with p.planning():  # a second fish plans too: the same pace
            reader(clock, p, 0.001, 2)
        assert clock.slept == [pytest.approx(0.008)] * 3 and p.paused_s == pytest.approx(0.024)
    reader(clock, p, 0.005, 2)
    assert len(clock.slept) == 3  # planning over: no pause


def test_a_quiet_bus_never_waits_while_fish_plan():
    clock = Clock()
    p = Pacer(share=0.05, slice_s=0.002, clock=clock, sleep=clock.sleep)
    with p.planning():
        for _ in range(1000):  # 100 us of reading every 10 ms: 1 % of the time
            clock.t += 0.0099
            reader(clock, p, 0.0001, 1)
    assert clock.slept == []


def test_a_share_outside_0_to_1_is_refused():
    with pytest.raises(ValueError, match="bus share 0 is not in"):
        Pacer(share=0)


def test_reading_charges_the_time_the_work_took():
    clock = Clock()
    p = Pacer(share=0.5, slice_s=0.002, clock=clock, sleep=clock.sleep, work_clock=clock)
    with p.planning():
        with p.reading():
            clock.t += 0.003
    assert clock.slept == [pytest.approx(0.003)]  # 3 ms of 3: back to half of 6


def test_a_reader_waiting_for_the_interpreter_is_not_charged_for_the_wait():
    clock = Clock()
    p = Pacer(share=0.05, slice_s=0.002, clock=clock, sleep=clock.sleep)  # bus work on this thread's processor time
    with p.planning():
        for _ in range(5):
            with p.reading():
                time.sleep(0.01)  # no processor time, as a thread waiting for the interpreter lock
                clock.t += 0.01
    assert clock.slept == []
