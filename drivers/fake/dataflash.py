"""A writer of ArduPilot DataFlash ``.bin`` logs, the self-describing binary format.

Each record is ``0xA3 0x95 TYPE`` followed by the packed payload (little-endian). Type 128
(FMT) describes every other type: id, total length, 4-character name, format characters and
comma-separated column names. pymavlink's ``DFReader.DFReader_binary`` reads what this writes.
The fake flight controller writes one per run; :data:`ARDUPILOT_FORMATS` holds the layouts it
uses, close to ArduPilot's own (floats where ArduPilot now logs floats).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path
from typing import BinaryIO

HEAD1 = 0xA3
HEAD2 = 0x95
FMT_TYPE = 0x80

# format character -> struct code (the subset of ArduPilot's table this writer needs)
_STRUCT = {"b": "b", "B": "B", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "d": "d",
           "n": "4s", "N": "16s", "Z": "64s", "c": "h", "C": "H", "e": "i", "E": "I",
           "L": "i", "M": "B", "q": "q", "Q": "Q"}
_SCALED = {"c": 100.0, "C": 100.0, "e": 100.0, "E": 100.0, "L": 1e7}

# name -> (format, columns). Units: TimeUS us; RCOU PWM us; ESC RPM mechanical rev/min,
# RawRPM electrical rev/min, Volt V, Curr A, Temp degC, CTot mAh; ATT deg; BAT V, A, mAh, Wh,
# degC, ohm, %; CTUN throttle 0..1, altitudes m above home, climb rates m/s (up positive).
ARDUPILOT_FORMATS: dict[str, tuple[str, str]] = {
    "PARM": ("QNff", "TimeUS,Name,Value,Default"),
    "MODE": ("QMBB", "TimeUS,Mode,ModeNum,Rsn"),
    "MSG": ("QZ", "TimeUS,Message"),
    "RCOU": ("Q" + "H" * 14, "TimeUS," + ",".join(f"C{i}" for i in range(1, 15))),
    "ESC": ("QBffffcfcI", "TimeUS,Instance,RPM,RawRPM,Volt,Curr,Temp,CTot,MotTemp,Err"),
    "ATT": ("QffffffffB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF"),
    "BAT": ("QBfffffcfB", "TimeUS,Inst,Volt,VoltR,Curr,CurrTot,EnrgTot,Temp,Res,RemPct"),
    "CTUN": ("Qffffff", "TimeUS,ThO,ThH,DAlt,Alt,DCRt,CRt"),
}


def run_log_path(where: str | Path, stamp: str) -> Path:
    """The file of one run: ``where`` itself if it names a ``.bin`` file, else
    ``where/fc-STAMP.bin`` (a folder collecting one log per run)."""
    p = Path(where)
    return p if p.suffix == ".bin" else p / f"fc-{stamp}.bin"


class DataFlashError(ValueError):
    """A record that does not fit its format."""


class _Format:
    __slots__ = ("columns", "fmt", "name", "packer", "scales", "type")

    def __init__(self, type_id: int, name: str, fmt: str, columns: str) -> None:
        if len(name) > 4 or len(fmt) > 16 or len(columns) > 64:
            raise DataFlashError(f"{name}: name <= 4, format <= 16, columns <= 64 characters")
        cols = columns.split(",")
        if len(cols) != len(fmt):
            raise DataFlashError(f"{name}: {len(fmt)} format characters, {len(cols)} columns")
        bad = [c for c in fmt if c not in _STRUCT]
        if bad:
            raise DataFlashError(f"{name}: unsupported format characters {bad}")
        self.type = type_id
        self.name = name
        self.fmt = fmt
        self.columns = cols
        self.packer = struct.Struct("<BBB" + "".join(_STRUCT[c] for c in fmt))
        self.scales = [_SCALED.get(c) for c in fmt]


class DataFlashWriter:
    """Writes records to a ``.bin`` file; call :meth:`close` (or use ``with``)."""

    def __init__(self, path: str | Path,
                 formats: dict[str, tuple[str, str]] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._formats: dict[str, _Format] = {}
        self._next_id = 129
        fmt_fmt = _Format(FMT_TYPE, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns")
        self._write_fmt(fmt_fmt)
        for name, (fmt, cols) in (formats or ARDUPILOT_FORMATS).items():
            self.define(name, fmt, cols)

    def define(self, name: str, fmt: str, columns: str) -> None:
        """Declare a message type (writes its FMT record)."""
        if name in self._formats:
            raise DataFlashError(f"{name}: defined twice")
        if self._next_id > 255:
            raise DataFlashError("no message type ids left")
        f = _Format(self._next_id, name, fmt, columns)
        self._next_id += 1
        self._formats[name] = f
        self._write_fmt(f)

    def _write_fmt(self, f: _Format) -> None:
        length = f.packer.size
        rec = struct.pack("<BBBBB4s16s64s", HEAD1, HEAD2, FMT_TYPE, f.type, length,
                          f.name.encode(), f.fmt.encode(), ",".join(f.columns).encode())
        self._raw(rec)

    def _raw(self, data: bytes) -> None:
        if self._f is None:
            raise DataFlashError(f"{self.path}: log already closed")
        self._f.write(data)

    def write(self, name: str, *values: float | int | str | bytes) -> None:
        """Write one record; values in column order, scaled formats given in real units."""
        f = self._formats.get(name)
        if f is None:
            raise DataFlashError(f"{name}: not defined")
        if len(values) != len(f.fmt):
            raise DataFlashError(f"{name}: {len(f.fmt)} values expected, got {len(values)}")
        out: list[float | int | bytes] = []
        for v, c, s in zip(values, f.fmt, f.scales, strict=True):
            if c in "nNZ":
                if not isinstance(v, str | bytes):
                    raise DataFlashError(f"{name}: text expected for a {c!r} column, got {v!r}")
                out.append(v.encode() if isinstance(v, str) else v)
            elif isinstance(v, str | bytes):
                raise DataFlashError(f"{name}: number expected for a {c!r} column, got {v!r}")
            elif s is not None:
                out.append(round(float(v) * s))
            elif c in "fd":
                out.append(float(v))
            else:
                out.append(int(v))
        try:
            self._raw(f.packer.pack(HEAD1, HEAD2, f.type, *out))
        except struct.error as e:
            raise DataFlashError(f"{name}: {e} (values {values!r})") from None

    def write_params(self, time_us: int, params: Sequence[tuple[str, float, float]]) -> None:
        """PARM records for (name, value, default) triples."""
        for name, value, default in params:
            self.write("PARM", time_us, name, value, default)

    def flush(self) -> None:
        """Push buffered records to the file."""
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        """Flush and close; further writes raise."""
        if self._f is not None:
            self._f.close()
            self._f = None

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._f is None

    def __enter__(self) -> DataFlashWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
