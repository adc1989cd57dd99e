"""The waypoint schedule a fish's lag is measured on (companion.schedule), by hand."""

import pytest

from companion.schedule import Schedule

# east 4 cells (4 s), hold 2 s, south 4 cells (4 s), then back west along row 4.5
ROUTE = [((0.5, 0.5), 0.0, 0.0), ((0.5, 4.5), 4.0, 6.0), ((4.5, 4.5), 10.0, 10.0), ((4.5, 0.5), 14.0, 14.0)]


def test_lag_is_measured_along_the_segment_between_departure_and_arrival():
    s = Schedule(ROUTE)
    assert s.lag((0.5, 1.5), now=1.0) == 0.0
    assert s.lag((0.5, 1.6), now=1.0) == pytest.approx(-0.1)  # a tenth of a cell ahead: early
    assert s.lag((0.7, 3.5), now=3.5) == pytest.approx(0.5)  # off the line, projected on it


def test_a_hold_window_is_on_time_throughout_and_early_or_late_outside_it():
    s = Schedule(ROUTE)
    assert s.lag((0.5, 4.5), now=3.0) == pytest.approx(-1.0)  # arrived a second early
    assert s.lag((0.5, 4.5), now=5.9) == 0.0
    assert s.lag((0.5, 4.5), now=7.0) == pytest.approx(1.0)  # should have left at 6


def test_a_fish_holding_a_little_short_of_its_waypoint_is_holding_not_late():
    # the vehicle holds where it reached the acceptance radius, 0.24 cells before the centre
    # (fleet16, fish 6: counted late on the segment, it was re-timed 10 s on and a fish that
    # planned round the drifting plan hit it as it left on time)
    s = Schedule(ROUTE)
    assert s.lag((0.5, 4.26), now=4.5) == 0.0
    assert s.lag((0.5, 4.26), now=5.9) == 0.0
    assert s.lag((0.5, 4.26), now=7.0) == pytest.approx(1.0)  # should have left at 6
    # a waypoint without a hold keeps the segment's measure: 0.24 cells short at its time is late
    assert Schedule(ROUTE[2:]).lag((4.5, 0.74), now=14.0) == pytest.approx(0.24)


def test_the_segment_pointer_only_moves_forward():
    s = Schedule(ROUTE)
    assert s.lag((4.5, 2.5), now=12.0) == 0.0  # on the last leg
    # a point of the first leg (due at 2 s): a search over every leg would call the fish 10 s late;
    # the pointer stays on the last leg, where the point projects halfway (due at 12 s)
    assert s.lag((0.5, 2.5), now=12.0) == 0.0
    assert s.k == 2


def test_a_fish_seen_only_after_it_turned_back_past_its_start_is_found_on_the_leg_it_is_on():
    # 64-fish ring, fish 13: out to a waypoint, back round it and on past the start; the companion
    # saw the fish at the start and next on the third leg, where the first leg is nearer than the
    # second: the pointer stayed on the first, the fish looked 8.6 s late, and each re-time shifted
    # its plan further, until another fish planned through where it really was
    back = [((1.5, 4.5), 0.0, 0.0), ((2.5, 6.5), 2.236, 2.236), ((3.5, 5.5), 3.650, 3.650), ((3.5, 0.5), 8.650, 8.650)]
    s = Schedule(back)
    assert s.lag((1.5, 4.5), now=0.0) == 0.0
    assert s.lag((3.5, 2.5), now=6.65) == pytest.approx(0.0)  # 3 cells down the third leg, on time
    assert s.k == 2


def test_the_pointer_does_not_move_on_to_a_leg_due_later_that_comes_back_near_the_fish():
    # a U-turn: the leg back along row 1.5 starts 4 s from now; the fish on row 0.5 is on the way out
    u_turn = [((0.5, 0.5), 0.0, 0.0), ((0.5, 4.5), 4.0, 4.0), ((1.5, 4.5), 5.0, 5.0), ((1.5, 0.5), 9.0, 9.0)]
    s = Schedule(u_turn)
    assert s.lag((1.0, 1.5), now=1.0) == pytest.approx(0.0)
    assert s.k == 0


def test_shifted_moves_every_time():
    s = Schedule(ROUTE)
    s.shifted(1.5)
    assert s.stops[1] == ((0.5, 4.5), 5.5, 7.5)
    assert s.lag((0.5, 2.5), now=3.5) == 0.0


def test_a_single_stop_is_a_window():
    s = Schedule([((2.5, 2.5), 5.0, 8.0)])
    assert (s.lag((2.5, 2.5), 4.0), s.lag((2.5, 2.5), 6.0), s.lag((2.5, 2.5), 9.0)) == (-1.0, 0.0, 1.0)
    with pytest.raises(ValueError):
        Schedule([])
