"""``hil-log``: inspect and export flight-recorder logs (:mod:`hil.core.recorder`).

``hil-log info LOG`` prints rows, fields, time span, whether the writer closed it
cleanly (or was killed and the log ends at its last flush) and any cut-off recorded.
``hil-log export LOG --to csv|h5 [--out PATH]`` writes a file MATLAB or pandas reads:
CSV with one column per scalar (``pos_x``, ``wrench_0``...), or HDF5 (needs h5py) with
one dataset per field and the sidecar metadata as attributes.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hil.cli.errors import guarded
from hil.core import recorder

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


def _info(path: Path) -> int:
    counted = np.load(path, mmap_mode="r")
    arr = recorder.load(path)
    side = recorder.read_sidecar(path) or {}
    print(f"{path}")
    print(f"  rows      {len(arr)}" + (f" ({len(arr) - len(counted)} recovered after the last "
                                         "header update)" if len(arr) > len(counted) else ""))
    if arr.dtype.names:
        print(f"  fields    {', '.join(arr.dtype.names)}")
    else:
        print(f"  width     {arr.shape[1] if arr.ndim > 1 else 1} float64")
    if arr.dtype.names and "t" in arr.dtype.names and len(arr):
        t = arr["t"]
        print(f"  time      {t[0]:.4f} .. {t[-1]:.4f} s ({t[-1] - t[0]:.4f} s)")
    if side:
        state = "closed cleanly" if side.get("closed") else "NOT closed (writer killed or running)"
        print(f"  status    {state}; dropped rows {side.get('dropped', 0)}")
        meta = side.get("meta") or {}
        for k, v in meta.items():
            print(f"  {k:<9} {v}")
    if arr.dtype.names and "cutoff" in arr.dtype.names and len(arr):
        cut = np.flatnonzero(arr["cutoff"] != 0)
        if len(cut):
            from hil.runtime.safety import CAUSE_NAMES

            i = int(cut[0])
            code = int(arr["cutoff"][i])
            name = CAUSE_NAMES[code] if 0 <= code < len(CAUSE_NAMES) else f"code {code}"
            when = f" at t = {arr['t'][i]:.4f} s" if "t" in arr.dtype.names else ""
            print(f"  cut-off   {name}{when} (row {i})")
        else:
            print("  cut-off   none")
    return 0


def _export(path: Path, to: str, out: Path | None) -> int:
    arr = recorder.load(path)
    side = recorder.read_sidecar(path) or {}
    if to == "csv":
        out = out or path.with_suffix(".csv")
        names, flat = _columns(arr)
        np.savetxt(out, flat, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
    else:
        try:
            import h5py
        except ImportError:
            print(f"{PROG}: export --to h5 needs h5py: pip install h5py "
                  "(or export --to csv)", file=sys.stderr)
            return 2
        out = out or path.with_suffix(".h5")
        with h5py.File(out, "w") as f:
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
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_info = sub.add_parser("info", help="summary of a log")
    p_info.add_argument("log", type=Path)
    p_exp = sub.add_parser("export", help="write CSV or HDF5")
    p_exp.add_argument("log", type=Path)
    p_exp.add_argument("--to", choices=("csv", "h5"), required=True)
    p_exp.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    try:
        if args.cmd == "info":
            return _info(args.log)
        return _export(args.log, args.to, args.out)
    except (OSError, ValueError, EOFError) as e:  # EOFError: an empty or cut-short file
        print(f"{PROG}: {args.log}: {e or 'empty or truncated'}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
