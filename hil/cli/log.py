"""``hil-log``: inspect and export flight-recorder logs (:mod:`hil.core.recorder`).

``hil-log info LOG`` prints rows, fields, time span, whether the writer closed it
cleanly (or was killed and the log ends at its last flush) and any cut-off recorded.
``hil-log export LOG --to csv|h5 [--out PATH]`` writes a file MATLAB or pandas reads:
CSV with one column per scalar (``pos_x``, ``wrench_0``...), or HDF5 (needs h5py) with
one dataset per field and the sidecar metadata as attributes. ``--to mcap`` (needs the
``scope`` extra) writes a flight log as the live scope's topics and 3-D scene, for
Foxglove and PlotJuggler (docs/scope.md).

Every log is checked before a row is printed or exported (:func:`hil.core.recorder.read`):
a file that is not a log or fails its checksum is one line and exit 2, and so is one
holding anything its checksum does not cover (a legacy file without one, rows after the
checksummed ones, a copy cut short, a writer that failed) unless ``--force`` is given:
then every complete row is read, with one warning line on stderr per thing not checked.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hil.cli.errors import ArgumentParser, guarded
from hil.core import recorder
from hil.core.files import FileRefused, OutputFailed, atomic_output, refuse_clobber

PROG = "hil-log"


def _columns(arr: np.ndarray) -> tuple[list[str], np.ndarray]:
    """(column names, float64[n, k]) for a structured or plain (n, width) log."""
    if arr.dtype.names is None:
        flat = arr.reshape(len(arr), -1).astype(np.float64, copy=False)
        return [f"c{i}" for i in range(flat.shape[1])], flat
    names: list[str] = []
    cols: list[np.ndarray] = []
    for name in arr.dtype.names:
        v = arr[name].reshape(len(arr), -1)
        w = v.shape[1]
        if w == 1:
            names.append(name)
        else:
            suffix = "xyz" if w == 3 else [str(i) for i in range(w)]
            names.extend(f"{name}_{s}" for s in suffix)
        cols.append(v)
    return names, np.hstack(cols) if cols else np.zeros((len(arr), 0))


class Unverified(ValueError):
    """A log holding rows or bytes its checksum does not cover, read without --force."""


def _read(path: Path, force: bool) -> recorder.LogFile:
    """The checked log. Anything its checksum does not vouch for refuses it, unless
    ``force``: then each such thing is a warning line and every complete row is read."""
    rec = recorder.read(path)
    problems = rec.unverified()
    if problems and not force:
        raise Unverified(f"not verified: {'; '.join(problems)} (--force reads it anyway, "
                         "saying what was not checked)")
    for note in rec.notes:
        print(f"{PROG}: warning: {path}: {note}", file=sys.stderr)
    return rec


def _cutoff_code(value: float) -> int | None:
    """A logged cause code as an int, or None when the cell holds no code at all."""
    return int(value) if np.isfinite(value) and float(value).is_integer() else None


def _info(path: Path, force: bool) -> int:
    rec = _read(path, force)
    arr = rec.rows
    side = recorder.read_sidecar(path) or {}
    print(f"{path}")
    extra = (f" ({rec.recovered} recovered after the last header update)" if rec.recovered
             else f" ({rec.missing} of the counted rows missing)" if rec.missing else "")
    print(f"  rows      {len(arr)}{extra}")
    print(f"  checksum  {rec.checksum}")
    if rec.state is not None:
        print(f"  writer    {rec.state}" + (" (killed, or still writing)"
                                             if rec.state == "open" else ""))
    if arr.dtype.names:
        print(f"  fields    {', '.join(arr.dtype.names)}")
    else:
        print(f"  width     {arr.shape[1] if arr.ndim > 1 else 1} {arr.dtype}")
    names = arr.dtype.names or ()
    scalar = {n for n in names if arr[n].ndim == 1}  # a field of one value per row
    if "t" in scalar and len(arr):
        t0, t1 = float(arr["t"][0]), float(arr["t"][-1])
        print(f"  time      {t0:.4f} .. {t1:.4f} s ({t1 - t0:.4f} s)")
    if side:
        state = "closed cleanly" if side.get("closed") else "NOT closed (writer killed or running)"
        print(f"  status    {state}; dropped rows {side.get('dropped', 0)}")
        meta = side.get("meta")
        for k, v in (meta.items() if isinstance(meta, dict) else ()):
            print(f"  {k:<9} {v}")
    truth = [n for n in ("pos", "zaxis") if n in names]
    if truth and len(arr):
        cols = np.concatenate([np.asarray(arr[n], np.float64).reshape(len(arr), -1)
                               for n in truth], axis=1)
        if not np.isfinite(cols).any():
            print(f"  truth     none ({', '.join(truth)} NaN: the runtime logged no true "
                  "state; no tracking error against the truth)")
        elif not cols.any():
            print(f"  truth     none ({', '.join(truth)} all zero: an older log without the "
                  "true state; no tracking error against the truth)")
    if "cutoff" in scalar and len(arr):
        cut = np.flatnonzero(arr["cutoff"] != 0)
        if len(cut):
            from hil.runtime.safety import CAUSE_NAMES

            i = int(cut[0])
            code = _cutoff_code(arr["cutoff"][i])
            name = (CAUSE_NAMES[code] if code is not None and 0 <= code < len(CAUSE_NAMES)
                    else f"code {arr['cutoff'][i]!r}")
            when = f" at t = {float(arr['t'][i]):.4f} s" if "t" in scalar else ""
            print(f"  cut-off   {name}{when} (row {i})")
        else:
            print("  cut-off   none")
    return 0


def _export_mcap(path: Path, arr: np.ndarray, out: Path | None, args) -> int:
    from hil.core.config import load_config
    from hil.runtime.flight import load_flight
    from hil.scope.address import EXTRA_HINT
    from hil.scope.mcap_export import export_mcap, rows_of

    try:
        import foxglove  # noqa: F401
    except ImportError:
        print(f"{PROG}: export --to mcap: {EXTRA_HINT}", file=sys.stderr)
        return 2
    cfg = load_config(args.config, args.set)
    rows = rows_of(arr)
    rate = args.rate
    if rate == "full":
        rate_hz = 1.0 / float(cfg["sim"]["dt_s"])
    elif rate is None:
        rate_hz = None
    else:
        try:
            rate_hz = float(rate)
        except ValueError:
            raise ValueError(f"--rate must be a number of Hz or 'full', got {rate!r:.20}"
                             ) from None
        cfg.replace({"scope.rate_hz": rate_hz})  # its rule, as a --set's
    waypoints = load_flight(args.flight).waypoints if args.flight else np.zeros((0, 3))
    out = out or path.with_suffix(".mcap")
    refuse_clobber(out, [path, recorder.sidecar_path(path)])
    counts = export_mcap(rows, cfg, waypoints, out, rate_hz)
    print(f"{out}: {len(rows)} rows as {counts['messages']} messages on "
          f"{sum(1 for v in counts['per_topic'].values() if v)} topics")
    return 0


def _export(path: Path, to: str, out: Path | None, force: bool, args=None) -> int:
    arr = _read(path, force).rows
    side = recorder.read_sidecar(path) or {}
    if to == "mcap":
        return _export_mcap(path, arr, out, args)
    if to == "csv":
        out = out or path.with_suffix(".csv")
        refuse_clobber(out, [path, recorder.sidecar_path(path)])
        names, flat = _columns(arr)
        with atomic_output(out) as fh:  # whole or not at all
            np.savetxt(fh, flat, delimiter=",", header=",".join(names), comments="",
                       fmt="%.17g")
    else:
        try:
            import h5py
        except ImportError:
            print(f"{PROG}: export --to h5 needs h5py: pip install h5py "
                  "(or export --to csv)", file=sys.stderr)
            return 2
        out = out or path.with_suffix(".h5")
        refuse_clobber(out, [path, recorder.sidecar_path(path)])
        with atomic_output(out) as fh, h5py.File(fh, "w") as f:
            if arr.dtype.names:
                for name in arr.dtype.names:
                    f.create_dataset(name, data=np.ascontiguousarray(arr[name]))
            else:
                f.create_dataset("rows", data=np.ascontiguousarray(arr))
            f.attrs["source"] = str(path)
            f.attrs["rows"] = len(arr)
            for k, v in side.items():
                f.attrs[k] = v if isinstance(v, (int, float, str, bool)) else json.dumps(v)
    print(f"{out}: {len(arr)} rows")
    return 0


@guarded("hil-log")
def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``hil-log``; returns the exit code (2 on usage/file errors)."""
    ap = ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_info = sub.add_parser("info", help="summary of a log")
    p_info.add_argument("log", type=Path)
    p_info.add_argument("--force", action="store_true",
                        help="read a log its checksum does not fully cover (legacy, cut "
                             "short, appended to, writer failed), saying what was not "
                             "checked")
    p_exp = sub.add_parser("export", help="write CSV, HDF5 or MCAP")
    p_exp.add_argument("log", type=Path)
    p_exp.add_argument("--to", choices=("csv", "h5", "mcap"), required=True)
    p_exp.add_argument("--rate", default=None, metavar="HZ|full",
                       help="--to mcap: messages per topic per second, min/max/last over "
                            "each window (default: scope.rate_hz); 'full' = every row")
    p_exp.add_argument("--flight", default=None, metavar="NAME|PATH",
                       help="--to mcap: the flight whose waypoints the 3-D view draws")
    p_exp.add_argument("--config", action="append", default=[], metavar="TOML",
                       help="--to mcap: the rig config the flight flew with (its geofence "
                            "and tick period; default: the shipped one)")
    p_exp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="--to mcap: one config key, as hil-sim's --set")
    p_exp.add_argument("--out", type=Path, default=None)
    p_exp.add_argument("--force", action="store_true",
                       help="export a log its checksum does not fully cover, saying what "
                            "was not checked")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "info":
            return _info(args.log, args.force)
        return _export(args.log, args.to, args.out, args.force, args)
    except (OSError, ValueError) as e:  # recorder.CorruptLog is a ValueError
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        named = isinstance(e, (FileRefused, OutputFailed))  # their text names the file
        print(f"{PROG}: {text}" if named else f"{PROG}: {args.log}: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
