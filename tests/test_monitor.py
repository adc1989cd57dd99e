"""The monitor's view of the fleet (pure logic: messages in, a table out)."""

from companion.bus import Message
from companion.monitor import FleetView


def test_the_table_shows_each_fish_with_its_rejected_input_and_the_malformed_count():
    v = FleetView()
    v.apply(Message("plan", 2, {"seq": 1797299683282, "status": "planned", "length_m": 12.5,
                                "times": [100.0, 130.0], "cells": [[0, 0], [1, 1]]}))
    v.apply(Message("pose", 2, {"stamp": 110.0, "row": 0, "col": 0, "link": "ok"}))
    v.apply(Message("status", 2, {"state": "running",
                                  "link": {"bad_data": 3, "foreign_system": 2, "bad_values": 1}, "sonar_rejected": 4}))
    v.apply(Message("status", 1, {"state": "lost", "link": {}}))
    lines = v.table({"plan": 2}).splitlines()
    assert lines[0].split() == ["fish", "status", "seq", "length", "eta", "cell", "age", "rejected", "link"]
    one, two = lines[1].split(), lines[2].split()
    assert one[:2] == ["1", "lost"] and one[-2] == "0"
    assert two[:6] == ["2", "running", "3282", "12.5m", "20s", "0,0"] and two[-2:] == ["10", "ok"]
    assert lines[-1] == "messages 4, malformed 2 {'plan': 2}"


def test_obstacle_reports_and_clears_drive_the_character_map():
    v = FleetView()
    v.apply(Message("obstacles", 1, {"cells": [[0, 1], [1, 1]], "cleared": []}))
    v.apply(Message("obstacles", 1, {"cells": [], "cleared": [[1, 1]]}))
    v.apply(Message("pose", 1, {"row": 1, "col": 0}))
    assert v.char_map(2, 2) == ".x\n1."
