"""The soak benchmark's bookkeeping (rqd/bench/soak.py), without running one: the script's
walk through the modes, the miss accounting from state messages, the host-stall window."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rqd.bench import soak


def _s(mode: str, sub: str = "", missed: int = 0, period: float = 0.02,
       pos: tuple[float, float] = (0.0, -0.18)) -> dict[str, Any]:
    return {"mode": mode, "substate": sub, "position": [pos[0], pos[1], 0.0],
            "loop": {"missed": missed, "stalls": 0, "period_s": period}, "failsafes": []}


def test_the_script_walks_arm_stand_roll_lie_and_again() -> None:
    sc = soak._Script()
    t = 0.0
    seen: list[str] = []

    def step(state: dict[str, Any], reply_ok: bool = True) -> str:
        nonlocal t
        t += 0.05
        verb, args = sc.next(state, t)
        if verb != "status":
            seen.append(verb if verb != "transition" else f"transition {args['to']}")
            sc.on_reply(verb, {"ok": reply_ok}, t)
        return verb

    assert step(_s("disarmed")) == "arm"
    step(_s("landed"))  # arm done
    assert step(_s("landed")) == "transition"
    for _ in range(60):
        step(_s("rolling", "holding"))
    assert seen[:4] == ["arm", "transition rolling", "roll", "roll"]
    assert "transition flying" in seen
    for _ in range(15):
        step(_s("landed"))
    assert seen.count("transition rolling") == 2 and sc.counts["cycles"] == 1
    assert sc.counts["transitions"] == 3 and sc.counts["rolls"] == 2


def test_rolls_go_forward_then_back_from_where_the_vehicle_is() -> None:
    sc = soak._Script()
    sc.phase = "roll1"
    verb, args = sc.next(_s("rolling", "holding", pos=(1.0, 2.0)), 0.0)
    assert verb == "roll" and args["path"]["from"] == [1.0, 2.0]
    assert args["path"]["to"] == [1.0 + soak.ROLL_DISTANCE, 2.0]
    sc.waiting = None
    _, back = sc.next(_s("rolling", "holding", pos=(1.4, 2.0)), 1.0)
    assert back["path"]["to"] == [1.4 - soak.ROLL_DISTANCE, 2.0]


def test_a_step_that_never_finishes_is_counted_and_stopped() -> None:
    sc = soak._Script()
    sc.phase = "stand"
    assert sc.next(_s("landed"), 0.0)[0] == "transition"
    assert sc.next(_s("transitioning"), 1.0)[0] == "status"
    assert sc.next(_s("landed"), soak.STEP_TIMEOUT + 1.0)[0] == "stop"
    assert sc.counts["step_timeouts"] == 1 and sc.phase == "stand"  # landed: stand up again


def test_refused_steps_are_retried() -> None:
    sc = soak._Script()
    assert sc.next(_s("disarmed"), 0.0)[0] == "arm"
    sc.on_reply("arm", {"ok": False, "error": {"code": "refused"}}, 0.0)
    assert sc.next(_s("disarmed"), 0.05)[0] == "arm"
    assert sc.counts["refused_steps"] == 1


def test_misses_are_taken_from_the_counter_increments() -> None:
    st = soak._States()
    for m in (0, 0, 2, 2, 3):
        st(_s("rolling", missed=m))
    assert [n for _, _, n in st.misses] == [2, 1]
    assert len(st.recv) == 5 and st.period == [0.02] * 5
    st({**_s("failsafe"), "failsafes": ["pose_stale"]})
    st({**_s("failsafe"), "failsafes": ["pose_stale"]})  # still on: counted once
    assert st.failsafes == {"pose_stale": 1}


def test_a_host_stall_explains_misses_near_it_only() -> None:
    class _S(soak._Sentinel):
        def __init__(self) -> None:  # no process
            self.stalls = [(10.0, 0.008)]

    s = _S()
    assert s.explains(10.1, 10.2)  # the stall just before the state that carried the miss
    assert s.explains(9.8, 9.95)  # just after
    assert not s.explains(11.0, 11.02) and not s.explains(8.0, 9.0)


def test_memtrace_names_the_line_whose_allocations_grow(tmp_path: Any) -> None:
    """rqd.bench.memtrace's watcher: after its first snapshot, a list that keeps growing
    shows up as the top growth with this file's line."""
    import json
    import threading
    import time
    import tracemalloc

    from rqd.bench import memtrace

    out = tmp_path / "trace.json"
    hoard: list[bytes] = []
    tracemalloc.start(1)
    stop = threading.Event()
    th = threading.Thread(target=memtrace._watch, args=(out, 0.1, stop), daemon=True)
    th.start()
    try:
        time.sleep(0.15)  # the first snapshot
        for _ in range(40):
            hoard.append(bytes(64 * 1024))  # 2.5 MiB over 0.4 s
            time.sleep(0.01)
        time.sleep(0.3)
    finally:
        stop.set()
        th.join(5)
        tracemalloc.stop()
    doc = json.loads(out.read_text())
    top = doc["top_growth"][0]
    src = Path(__file__).read_text().splitlines()
    line = next(i + 1 for i, text in enumerate(src) if text.endswith("# 2.5 MiB over 0.4 s"))
    assert top["where"].endswith(f"test_soak.py:{line}"), top
    assert top["growth_kib"] > 1024 and doc["traced_mib"] > 1
    assert memtrace.main(["x.json", "1"]) == 2  # usage



def test_the_soak_runs_on_a_bench_supply(sim_config: Any) -> None:
    """A pack big enough for the soak's duration, everything else the sim config's."""
    one = sim_config.vehicle.battery.capacity_mah
    assert soak.bench_supply(sim_config, 60.0).vehicle.battery.capacity_mah == one
    big = soak.bench_supply(sim_config, 1800.0)
    assert big.vehicle.battery.capacity_mah == 3 * one
    assert big.vehicle.battery.cells == sim_config.vehicle.battery.cells
    assert big.vehicle.mass == sim_config.vehicle.mass and big.fakes == sim_config.fakes
