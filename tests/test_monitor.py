"""The monitor's view of the fleet (pure logic: messages in, rows and a character map out)."""

from companion.bus import Message
from companion.fleetview import COLUMNS, FleetView
from companion.monitor import Display


def test_each_fish_row_shows_its_state_plan_and_rejected_input():
    v = FleetView()
    v.apply(Message("plan", 2, {"seq": 1797299683282, "status": "planned", "length_m": 12.5,
                                "times": [100.0, 130.0], "cells": [[0, 0], [1, 1]]}))
    v.apply(Message("pose", 2, {"stamp": 110.0, "row": 0, "col": 0, "link": "ok", "state": "running"}))
    v.apply(Message("status", 2, {"state": "running", "sonar_rejected": 4, "sonar_skipped": 9,
                                  "link": {"bad_data": 3, "foreign_system": 2, "bad_values": 1, "sent": 80}}))
    v.apply(Message("status", 1, {"state": "lost", "link": {}}))
    one, two = (dict(zip(COLUMNS, row)) for row in v.rows(now=v.fish[2].updated))
    assert (one["status"], one["rejected"]) == ("lost", "0")
    assert [two[k] for k in ("status", "seq", "length", "eta", "cell", "age", "rejected", "link")] == \
        ["running", "3282", "12.5m", "20s", "0,0", "0.0s", "10", "ok"]  # skipped pings and sends are not bad input
    assert v.footer({"plan": 2}) == "messages 4, malformed 2 {'plan': 2}"


def test_a_monitor_that_joins_late_shows_a_swimming_fish_running_at_its_first_pose():
    v = FleetView()
    v.apply(Message("status", 1, {"state": "waiting_position", "link": {}}))  # an old status, repeated
    assert v.fish[1].state == "waiting_position"
    v.apply(Message("pose", 1, {"stamp": 5.0, "row": 3, "col": 4, "link": "ok", "state": "running"}))
    assert v.fish[1].state == "running"
    v.apply(Message("plan", 1, {"seq": 9, "status": "reached", "times": [5.0], "cells": [[3, 4]]}))
    assert v.fish[1].state == "reached"
    assert not v.apply(Message("plan", 1, {"seq": 8, "status": "planned", "times": [], "cells": []}))
    assert v.fish[1].state == "reached"  # an older plan changes nothing


def test_without_a_terminal_the_display_prints_one_line_per_change(capsys):
    v = FleetView()
    v.apply(Message("pose", 1, {"stamp": 5.0, "row": 3, "col": 4, "link": "ok", "state": "running"}))
    with Display("f") as d:
        d.draw(v, {})
        v.apply(Message("pose", 1, {"stamp": 5.5, "row": 3, "col": 5, "link": "ok", "state": "running"}))
        d.draw(v, {})  # only the cell changed: no new line
        v.apply(Message("pose", 1, {"stamp": 6.0, "row": 3, "col": 6, "link": "lost", "state": "lost"}))
        d.draw(v, {})
    assert capsys.readouterr().out.splitlines() == [
        "fish 1 status running seq - length - eta - cell 3,4 rejected - link ok",
        "fish 1 status lost seq - length - eta - cell 3,6 rejected - link lost",
    ]


def test_obstacle_reports_and_clears_drive_the_character_map():
    v = FleetView()
    v.apply(Message("obstacles", 1, {"cells": [[0, 1], [1, 1]], "cleared": []}))
    v.apply(Message("obstacles", 1, {"cells": [], "cleared": [[1, 1]]}))
    v.apply(Message("pose", 1, {"row": 1, "col": 0}))
    assert v.char_map(2, 2) == ".x\n1."
