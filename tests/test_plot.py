"""``candiag plot``: the timeline built from an event log (pure), and the
picture checked by its content: the SVG keeps its text, and each state bar,
mark and repair step carries an id, so the rows, the marks and the recovery
annotation are read back from the file."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest

from candiag.cli import main
from candiag.plot import build_timeline
from tests.test_metrics import feed, nodes_agent  # noqa: F401  (fixture)
from tests.test_replay import ROBOT, robot_bus, write_log

SVG = "{http://www.w3.org/2000/svg}"

#: an event log as the agent writes it (times on the agent's monotonic clock)
RECORDS = [
    {"t": 10.0, "event": "started"},
    {"t": 10.1, "event": "ok", "observer": "drive_heartbeat", "at": 10.1},
    {"t": 10.1, "event": "ok", "observer": "sonar_heartbeat", "at": 10.1},
    {"t": 11.0, "event": "fault injected", "fault": "silence-drive"},
    {"t": 11.35, "event": "violated", "observer": "drive_heartbeat", "at": 11.3},
    {"t": 12.0, "event": "diagnosis", "components": ["drive"]},
    {"t": 12.0, "event": "plan", "restart": ["drive"]},
    {"t": 12.6, "event": "step", "action": "reinit", "component": "drive", "ok": True,
     "duration_ms": 600.0},
    {"t": 12.6, "event": "repaired", "components": ["drive"]},
    {"t": 12.7, "event": "ok", "observer": "drive_heartbeat", "at": 12.7},
    {"t": 12.7, "event": "ok", "observer": "sonar_heartbeat", "at": 12.7},
    {"t": 12.8, "event": "recovered", "components": ["drive"], "recover_ms": 1500.0},
]


def test_the_timeline_has_a_row_per_observer_and_the_marks_in_order():
    tl = build_timeline(RECORDS)
    assert list(tl.rows) == ["drive_heartbeat", "sonar_heartbeat"]
    drive = [(round(a, 2), round(b, 2), s) for a, b, s in tl.rows["drive_heartbeat"]]
    # unknown from the start, ok, violated at the change's own time (at), reset after the repair
    assert drive == [(0.0, 0.1, "unknown"), (0.1, 1.3, "ok"), (1.3, 2.6, "violated"),
                     (2.6, 2.7, "unknown"), (2.7, round(tl.end, 2), "ok")]
    assert [(m.kind, round(m.t, 2)) for m in tl.marks] == [
        ("fault", 1.0), ("diagnosis", 2.0), ("repaired", 2.6), ("recovered", 2.8)]
    assert tl.marks[1].text == "AB(drive)"
    assert [(round(a, 2), round(b, 2), text, ok) for a, b, text, ok in tl.steps] == \
        [(2.0, 2.6, "reinit drive", True)]
    # from the injected fault (1.0 s) to the recovery (2.8 s)
    assert [(round(a, 2), round(b, 2), round(ms)) for a, b, ms in tl.recoveries] == [(1.0, 2.8, 1800)]


def svg_content(path) -> tuple[list[str], list[str]]:
    """The texts and the element ids of an SVG."""
    root = ET.parse(path).getroot()
    texts = ["".join(el.itertext()).strip() for el in root.iter(f"{SVG}text")]
    ids = [el.get("id") for el in root.iter() if el.get("id")]
    return texts, ids


def test_the_picture_shows_the_rows_the_marks_the_steps_and_the_recovery(tmp_path, capsys):
    log = tmp_path / "events.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in RECORDS))
    out = tmp_path / "timeline.svg"
    assert main(["plot", str(log), "-o", str(out)]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {out}: 2 observers, 4 marks, 1 repair steps")
    texts, ids = svg_content(out)
    for label in ("drive_heartbeat", "sonar_heartbeat", "repair", "fault: silence-drive",
                  "AB(drive)", "repaired", "recovered", "reinit drive", "recovered in 1800 ms",
                  "time (s)", "events.jsonl"):
        assert label in texts, label
    assert ids.count("state-drive_heartbeat-violated") == 1
    assert ids.count("state-sonar_heartbeat-violated") == 0
    assert ids.count("step") == 1
    for kind in ("fault", "diagnosis", "repaired", "recovered"):
        assert f"mark-{kind}" in ids


def test_a_png_is_a_png(tmp_path):
    log = tmp_path / "events.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in RECORDS))
    assert main(["plot", str(log), "-o", str(tmp_path / "t.png")]) == 0
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_real_agents_event_log_plots(nodes_agent, tmp_path):  # noqa: F811
    agent = nodes_agent
    feed(agent, 1.0)
    feed(agent, 3.0, drive=False)
    with agent.lock:
        agent.core.repair_done(agent.clock_.now, True)
    feed(agent, 1.0)
    agent.log.close()
    out = tmp_path / "agent.svg"
    assert main(["plot", str(agent.log.path), "-o", str(out)]) == 0
    texts, ids = svg_content(out)
    assert "drive_heartbeat" in texts and "sonar_heartbeat" in texts and "AB(drive)" in texts
    assert "state-drive_heartbeat-violated" in ids and "mark-recovered" in ids
    assert any(t.startswith("recovered in ") for t in texts)


def test_a_replay_plots(tmp_path, capsys):
    log = tmp_path / "bus.log"
    write_log(log, robot_bus(drive_until=2.0))
    assert main(["replay", ROBOT, str(log), "--json"]) == 1
    replayed = tmp_path / "replay.jsonl"
    replayed.write_text(capsys.readouterr().out)
    assert main(["plot", str(replayed), "-o", str(tmp_path / "replay.svg")]) == 0
    texts, ids = svg_content(tmp_path / "replay.svg")
    assert "drive_heartbeat" in texts and "AB(drive)" in texts
    assert "state-drive_heartbeat-violated" in ids


@pytest.mark.parametrize("case, message", [
    ("missing", "error: no such file: "),
    ("empty", "error: no events to plot"),
    ("pdf", "error: the picture's name must end in .svg or .png, got t.pdf"),
])
def test_bad_input_is_a_clear_error_and_writes_nothing(tmp_path, capsys, case, message):
    log = tmp_path / "events.jsonl"
    if case != "missing":
        log.write_text("" if case == "empty" else json.dumps(RECORDS[1]) + "\n")
    out = tmp_path / ("t.pdf" if case == "pdf" else "t.svg")
    assert main(["plot", str(log), "-o", str(out)]) == 2
    assert capsys.readouterr().err.startswith(message)
    assert not out.exists()
