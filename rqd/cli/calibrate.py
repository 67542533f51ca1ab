"""``rqd calibrate rotor --log FILE.bin``: Eq. 2 and k_f from an ArduPilot DataFlash log.

Prints the config section to paste into the vehicle file, the sample counts and the fit's
residuals (RMS, R^2, percentiles); ``--json`` prints one JSON object instead. Exit 0 on a fit,
1 with a message naming the problem for a log that cannot be used or a bad config.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from rqd.calibrate import CalibrationError, calibrate_rotors
from rqd.config import ConfigError, bundled_config_dir, load_config


def register(sub: Any) -> None:
    """Add ``calibrate`` to the CLI."""
    p = sub.add_parser("calibrate", help="calibrate the vehicle from flight logs")
    csub = p.add_subparsers(dest="calibrate_command", metavar="WHAT")
    r = csub.add_parser("rotor", help="fit DShot -> rotor speed (Eq. 2) and k_f from a .bin log")
    r.add_argument("--log", required=True, metavar="FILE.bin", help="ArduPilot DataFlash log")
    r.add_argument("--config", default=None, metavar="FILE",
                   help="config with the vehicle (mass for k_f, 3D band); default sim.toml")
    r.add_argument("--settle", type=float, default=0.15,
                   help="seconds a motor output must be steady before its RPM counts")
    r.add_argument("--pwm-tol", type=int, default=0, metavar="US",
                   help="PWM change [us] still counted as steady (default 0)")
    r.add_argument("--json", action="store_true", help="print the result as JSON")
    r.set_defaults(func=rotor)
    p.set_defaults(func=lambda a: (p.print_help(sys.stderr), 2)[1])


def rotor(args: argparse.Namespace) -> int:
    """Run the rotor calibration and report."""
    path = args.config or str(bundled_config_dir() / "sim.toml")
    try:
        cfg = load_config(path)
    except ConfigError as e:
        for prob in e:
            print(f"{path}: {prob}", file=sys.stderr)
        return 1
    if not args.settle > 0 or args.pwm_tol < 0:
        print("rqd calibrate rotor: --settle must be > 0 and --pwm-tol >= 0", file=sys.stderr)
        return 2
    try:
        res = calibrate_rotors(args.log, cfg.vehicle, settle=args.settle,
                               pwm_tol=args.pwm_tol)
    except CalibrationError as e:
        if args.json:
            print(json.dumps({"ok": False, "log": args.log, "error": str(e)}))
        print(f"rqd calibrate rotor: {e}", file=sys.stderr)
        return 1
    resid = np.asarray(res.residuals)
    pct = {f"p{q}": float(np.percentile(np.abs(resid), q)) for q in (50, 95, 100)}
    if args.json:
        print(json.dumps({
            "ok": True, "log": args.log,
            "dshot": {"p1": res.p1, "p2": res.p2, "p3": res.p3},
            "k_f": res.k_f, "k_f_note": res.k_f_note,
            "samples": res.samples, "samples_per_rotor": list(res.samples_per_rotor),
            "samples_total": res.samples_total, "reversed_samples": res.reversed_samples,
            "ground_only": res.ground_only,
            "hover_samples": res.hover_samples, "hover_seconds": res.hover_seconds,
            "residual_rms": res.residual_rms, "r_squared": res.r_squared,
            "abs_residual_percentiles": pct, "throttle_range": list(res.throttle_range),
            "toml": res.toml(cfg.vehicle)}))
        return 0
    print(f"# rqd calibrate rotor --log {args.log}")
    print(res.toml(cfg.vehicle))
    print(f"# fit: {res.samples} samples (per rotor {list(res.samples_per_rotor)}) of "
          f"{res.samples_total} paired ({'on the ground only' if res.ground_only else 'ground and air'}"
          f"); {res.reversed_samples} reversed-spin samples left out")
    print(f"# DShot throttle range {res.throttle_range[0]:.0f}..{res.throttle_range[1]:.0f}")
    print(f"# residuals: RMS {res.residual_rms:.2f} rad/s, R^2 {res.r_squared:.6f}, |r| "
          f"median {pct['p50']:.2f}, 95% {pct['p95']:.2f}, max {pct['p100']:.2f} rad/s")
    print(f"# k_f: {res.k_f_note}")
    return 0
