"""Smoke runs of every ``rqd bench`` section but the footprint (which holds a daemon for
20 s even when quick): each returns its figures under the keys its table and the README read.
Shortened where a section has knobs for it; no timing is asserted, only that figures exist."""

from __future__ import annotations

import math
from typing import Any

import pytest

from rqd.bench import loop, mpc, plant, sim, tick, zenoh


def _figures(d: dict[str, Any], *keys: str) -> None:
    for k in keys:
        assert k in d, k
        assert isinstance(d[k], int | float) and math.isfinite(d[k]), (k, d[k])


def test_mpc_section_has_every_peer() -> None:
    res = mpc.run(quick=True, seconds=0.4)
    for n in ("N=20", "N=50"):
        r = res[n]
        for peer in ("ours", "ours-world", "casadi-ipopt", "cvxpy", "tinympc"):
            assert peer in r, peer
            if "error" not in r[peer]:  # an optional peer may be missing: it says so
                _figures(r[peer], "median_us", "p99_us", "rms_mm", "ratio_to_ours")
        if "median_us" in r["casadi-ipopt"]:
            _figures(r, "ipopt_over_ours", "ours_vs_ipopt_rms_mm")
    assert "targets" in mpc.table(res)


def test_tick_section() -> None:
    res = tick.run(quick=True)
    for k in ("rolling", "transition"):
        _figures(res[k], "median", "p99", "n")
        assert res[k]["n"] > 10
    assert "target" in tick.render(res)


@pytest.mark.sim
def test_sim_section() -> None:
    res = sim.run(quick=True)
    for k in ("rolling", "hybrid"):
        _figures(res[k], "speedup", "sim_s", "wall_s")
        assert res[k]["passed"]
    assert "speed-up" in sim.render(res)


@pytest.mark.realtime
def test_loop_section_with_the_command_flood() -> None:
    res = loop.run(quick=True, seconds=0.2, daemon_seconds=0.5, rates=(100,))
    e = res["rates"]["100"]
    for k in ("time.sleep", "asyncio.sleep", "rqd"):
        _figures(e[k], "median", "p99", "missed")
    d = res["daemon"]["100"]
    for load in ("idle", "flood"):
        _figures(d[load]["rqd"], "median", "p99", "missed", "n")
        _figures(d[load]["time.sleep"], "median", "p99", "missed", "n")
    flood = d["flood"]
    assert flood["flood"]["sent"] > 0 and flood["commands"]["commands"] > 0
    assert "flood" in loop.render(res)
    fx = res["foxglove"]  # the daemon with the live view off, on, and a client attached
    for k in ("off", "on", "client"):
        _figures(fx[k], "median", "p99", "missed", "n")
    assert fx["client"]["messages"] > 0 and "/scene" in fx["client"]["topics"]
    assert "live Foxglove view" in loop.render(res)


@pytest.mark.realtime
def test_zenoh_section() -> None:
    res = zenoh.run(quick=True)
    for k in ("state_latency_us", "command_rtt_us"):
        _figures(res[k], "median", "p99")
        _figures(res["mtls"][k], "median", "p99")  # the same over mutual TLS
    assert "command_rtt (mtls)" in zenoh.render(res)


def test_plant_section() -> None:
    res = plant.run(quick=True)
    _figures(res, "plant_rate_hz", "power_rolling_w", "power_hover_w", "rolling_radius_m")
    assert any(k.startswith("rtf_rolling_") for k in res)
    assert "plant" in plant.render(res)
