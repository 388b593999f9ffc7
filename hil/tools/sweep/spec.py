"""A sweep spec: which lockstep flights to fly, expanded into runs before any flies.

A spec is a TOML file::

    [sweep]
    name = "latency"                       # results go to sweeps/<name>/ by default
    flights = ["hover", "traj_1s"]         # shipped names or flight-file paths
    estimates = "none"                     # "none": cold start (hil-sim --estimates none)
    duration_s = 0.0                       # 0: each flight's own length
    set = ["vicon.rate_hz=200.0"]          # fixed overrides, --set syntax
    over = ["sim.robot_seed", "sim.seed"]  # keys aggregated over (the rest make cells)
    metrics = ["rms_cm.x", "rms_cm.y", "rms_cm.z", "max_err_cm"]
    seed_per_flight = 100                  # flight i flies sim.seed + 100 i (Table I's
                                           # rows: the same robot, fresh noise; 0 = off)

    [grid]                                 # the cartesian product of these
    "controller.kind" = ["single_loop", "cascaded"]
    "vicon.latency_s" = { from = 0.002, to = 0.016, step = 0.002 }
    "sim.robot_seed" = { from = 1, to = 20 }

    [zip]                                  # lists of one length that vary together
    "sim.seed" = [101, 102]                # (crossed with the grid as one axis)

    [random]                               # per-run draws, reproducible from seed
    draws = 10                             # each grid point gets this many
    seed = 1
    "robot.drag_N_s_m" = { uniform = [1.5e-4, 2.5e-4] }

Every value goes through the config's own validation (unknown keys, type changes,
ranges): a bad spec fails before any run, with one line naming the key. Each run is
identified by the sha256 of its flight, duration, estimates and fully resolved
config, so a result is reproducible and a repeated run is flown once.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.core import jsonsafe
from hil.core.config import ConfigError, RigConfig, get, load_config, load_toml
from hil.runtime.flight import load_flight, resolve_flight

# a spec that expands past this is a mistake, not a study (20,000 lockstep flights are
# about 10 min on two cores; the largest spec expands, every run validated, in seconds)
MAX_RUNS = 20_000
NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")
DEFAULT_METRICS = ("rms_cm.x", "rms_cm.y", "rms_cm.z", "max_err_cm")
METRICS = ("rms_cm.x", "rms_cm.y", "rms_cm.z", "max_err_cm", "wall_s", "rtf")
# [sweep]'s keys and what an absent one means (the spec's own defaults: not config keys)
SWEEP_DEFAULTS: dict[str, Any] = {
    "name": None,  # the spec file's stem
    "description": "",
    "flights": None,  # required
    "estimates": "none",
    "duration_s": 0.0,
    "set": [],
    "over": None,  # the swept seeds
    "metrics": list(DEFAULT_METRICS),
    "seed_per_flight": 0,
}
SPEC_KEYS = set(SWEEP_DEFAULTS)


class SpecError(ValueError):
    """A spec refused before any run; the message names the key."""


@dataclass(frozen=True)
class Run:
    """One lockstep flight of a sweep: what it flies and its identity."""

    run_id: str
    flight: str
    duration_s: float | None
    params: dict[str, Any]  # the swept keys' values (dotted key -> value)
    config: dict[str, Any] = field(repr=False)


@dataclass
class Sweep:
    name: str
    description: str
    flights: list[str]
    duration_s: float | None
    over: list[str]
    metrics: list[str]
    swept: list[str]  # every key that varies (grid, zip, random)
    runs: list[Run]


def _range(key: str, v: dict[str, Any]) -> list[Any]:
    extra = set(v) - {"from", "to", "step"}
    if extra or "from" not in v or "to" not in v:
        raise SpecError(f"grid.{key}: a range is {{ from = A, to = B[, step = S] }}")
    a, b = v["from"], v["to"]
    step = v.get("step", 1)
    if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in (a, b, step)):
        raise SpecError(f"grid.{key}: from, to and step must be numbers")
    if not all(math.isfinite(x) for x in (a, b, step)):
        raise SpecError(f"grid.{key}: from, to and step must be finite")
    if not step > 0 or b < a:
        raise SpecError(f"grid.{key}: needs step > 0 and to >= from")
    n = int(math.floor((b - a) / step + 1e-9)) + 1
    if n > MAX_RUNS:
        raise SpecError(f"grid.{key}: {n} values (at most {MAX_RUNS} runs)")
    if all(isinstance(x, int) for x in (a, b, step)):
        return [a + i * step for i in range(n)]
    return [round(a + i * step, 12) for i in range(n)]


def _values(section: str, key: str, v: Any) -> list[Any]:
    if isinstance(v, dict):
        return _range(key, v)
    if not isinstance(v, list) or not v:
        raise SpecError(f"{section}.{key}: give a non-empty list (or a range table)")
    return list(v)


def _draw(key: str, dist: Any, rng: np.random.Generator) -> float | Any:
    if not isinstance(dist, dict) or len(dist) != 1:
        raise SpecError(f"random.{key}: one of {{ uniform = [lo, hi] }}, "
                        f"{{ normal = [mean, sd] }}, {{ choice = [...] }}")
    (kind, arg), = dist.items()
    if kind == "choice" and isinstance(arg, list) and arg:
        return arg[int(rng.integers(len(arg)))]
    if kind in ("uniform", "normal") and isinstance(arg, list) and len(arg) == 2:
        if not all(isinstance(x, int | float) and not isinstance(x, bool)
                   and math.isfinite(x) for x in arg):
            raise SpecError(f"random.{key}: {kind}'s two parameters must be finite numbers, "
                            f"got {arg!r:.60}")
        a, b = float(arg[0]), float(arg[1])
        if kind == "uniform" and not a <= b:
            raise SpecError(f"random.{key}: uniform = [lo, hi] needs lo <= hi")
        if kind == "normal" and not b >= 0:
            raise SpecError(f"random.{key}: normal = [mean, sd] needs sd >= 0")
        return float(rng.uniform(a, b) if kind == "uniform" else rng.normal(a, b))
    raise SpecError(f"random.{key}: bad {kind!r} ({arg!r})")


def run_id(flight: str, duration_s: float | None, estimates: str, cfg: RigConfig) -> str:
    """sha256 of everything a run depends on (hex, 16 digits)."""
    blob = json.dumps({"flight": flight, "duration_s": duration_s, "estimates": estimates,
                       "config": cfg}, sort_keys=True, default=jsonsafe.default)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _resolve(base: RigConfig, params: dict[str, Any]) -> RigConfig:
    """One run's config: the validated base with ``params`` laid over it, checked by the
    swept keys' rules and every rule between keys (the rest did not change)."""
    try:
        return base.replace(params)
    except ConfigError as exc:
        raise SpecError(str(exc)) from None


def _check_name(name: Any) -> str:
    """The results folder's name: one plain path component (it names a folder under
    sweeps/, so a name with a separator or '..' would write outside it)."""
    text = str(name)
    if not 1 <= len(text) <= 100 or not set(text) <= NAME_CHARS or text in (".", ".."):
        raise SpecError(f"sweep.name: {text!r:.60} must be 1-100 letters, digits, '.', '_' "
                        "or '-' (it names the results folder under sweeps/), not a path")
    return text


def _check_flights(flights: list[Any], base: RigConfig, duration_s: float | None) -> None:
    """Every flight loads (a non-finite waypoint is refused here, not in every run) and is
    flyable on the base config: its feasibility and its length against the rig's."""
    from hil.rig.assembly import flight_ticks
    from hil.runtime.flight import FlightLimits, check_feasible

    for f in flights:
        try:
            fl = load_flight(str(f))
            check_feasible(fl, FlightLimits.from_config(base))
            flight_ticks(base, fl, duration_s)
        except (ConfigError, FileNotFoundError, ValueError) as exc:
            raise SpecError(f"sweep.flights: {f}: {exc}") from None


def load_spec(path: str | Path, extra_sets: list[str] | None = None) -> Sweep:
    """Read and expand ``path``; every run's config resolved and validated here. Anything
    malformed is a :class:`SpecError`, one line (a value of the wrong type included)."""
    p = Path(path)
    if not p.exists():
        raise SpecError(f"{p}: no such spec file")
    try:
        raw = load_toml(p, "spec")
    except ConfigError as exc:
        raise SpecError(f"spec {p}: {exc.detail}") from None
    try:
        return _expand(p, raw, extra_sets)
    except SpecError:
        raise
    except (TypeError, ValueError, AttributeError, KeyError) as exc:  # a wrong-typed value
        raise SpecError(f"spec {p}: malformed ({type(exc).__name__}: {exc})") from None


def _expand(p: Path, raw: dict[str, Any], extra_sets: list[str] | None) -> Sweep:
    """The spec's runs, every config resolved and validated."""
    for table in ("sweep", "grid", "zip", "random"):
        if table in raw and not isinstance(raw[table], dict):
            raise SpecError(f"{table}: expected a table")
    unknown = set(raw) - {"sweep", "grid", "zip", "random"}
    if unknown:
        raise SpecError(f"{sorted(unknown)[0]}: unknown section (sweep, grid, zip, random)")
    given = raw.get("sweep", {})
    bad = set(given) - SPEC_KEYS
    if bad:
        raise SpecError(f"sweep.{sorted(bad)[0]}: unknown key")
    s = {**SWEEP_DEFAULTS, **given}
    flights = s["flights"]
    if not isinstance(flights, list) or not flights:
        raise SpecError("sweep.flights: name at least one flight")
    for f in flights:
        try:
            resolve_flight(str(f))
        except (ConfigError, FileNotFoundError, ValueError) as exc:
            raise SpecError(f"sweep.flights: {exc}") from None
    estimates = s["estimates"]
    if estimates != "none":
        raise SpecError('sweep.estimates: only "none" (a cold start) is supported')
    dur = s["duration_s"]
    if isinstance(dur, bool) or not isinstance(dur, (int, float)) or not (
            math.isfinite(dur) and 0.0 <= dur <= 600.0):
        raise SpecError("sweep.duration_s: 0 (the flight's length) to 600 s")
    dur = float(dur)  # as before: the run ids of an existing sweep stay the same
    if not isinstance(s["metrics"], list):
        raise SpecError("sweep.metrics: expected a list of metric names")
    metrics = list(s["metrics"])
    per_flight = s["seed_per_flight"]
    if not isinstance(per_flight, int) or isinstance(per_flight, bool) or not \
            0 <= per_flight <= 1_000_000:
        raise SpecError("sweep.seed_per_flight: an integer offset, 0 (off) to 1000000")
    for m in metrics:
        if m not in METRICS:
            raise SpecError(f"sweep.metrics: {m!r} is not one of {', '.join(METRICS)}")
    try:
        base = load_config(overrides=[*(s["set"] or []), *(extra_sets or [])])
    except ConfigError as exc:
        raise SpecError(f"sweep.set: {exc}") from None
    name = _check_name(s["name"] if s["name"] is not None else "".join(
        c if c in NAME_CHARS else "_" for c in p.stem)[:100] or "sweep")
    _check_flights(flights, base, dur or None)

    grid = {k: _values("grid", k, v) for k, v in raw.get("grid", {}).items()}
    zipped = {k: _values("zip", k, v) for k, v in raw.get("zip", {}).items()}
    if len({len(v) for v in zipped.values()}) > 1:
        raise SpecError(f"zip.{next(iter(zipped))}: every zip list needs the same length")
    rnd = dict(raw.get("random", {}))
    draws = int(rnd.pop("draws", 1 if rnd else 0))
    rseed = int(rnd.pop("seed", 0))
    if rnd and not 1 <= draws <= MAX_RUNS:
        raise SpecError("random.draws: 1 or more")
    swept = [*grid, *zipped, *rnd]
    for key in swept:
        try:
            get(base, key)
        except (KeyError, TypeError):
            raise SpecError(f"{key}: unknown config key") from None
    if len(set(swept)) != len(swept):
        raise SpecError("a key is swept twice (grid, zip and random must not overlap)")
    over = list(s["over"] if s["over"] is not None
                else [k for k in ("sim.robot_seed", "sim.seed") if k in swept])
    for k in over:
        if k not in swept:
            raise SpecError(f"sweep.over: {k} is not swept")

    n_grid = math.prod(len(v) for v in grid.values()) if grid else 1
    n_zip = len(next(iter(zipped.values()))) if zipped else 1
    total = len(flights) * n_grid * n_zip * max(draws, 1)
    if total > MAX_RUNS:
        raise SpecError(f"the spec expands to {total} runs (at most {MAX_RUNS})")
    rng = np.random.default_rng(rseed)
    runs: list[Run] = []
    seen: set[str] = set()
    for combo in itertools.product(*grid.values()):
        point = dict(zip(grid, combo, strict=True))
        for zi in range(n_zip):
            zp = {k: v[zi] for k, v in zipped.items()}
            for _ in range(max(draws, 1)):
                dp = {k: _draw(k, d, rng) for k, d in rnd.items()}
                params = {**point, **zp, **dp}
                cfg0 = _resolve(base, params)
                for i, f in enumerate(flights):
                    cfg = cfg0
                    if per_flight and i:
                        cfg = _resolve(
                            cfg0, {"sim.seed": int(cfg0["sim"]["seed"]) + per_flight * i})
                    rid = run_id(str(f), dur or None, estimates, cfg)
                    if rid in seen:
                        continue
                    seen.add(rid)
                    # read-only, shared with the base where unswept
                    runs.append(Run(rid, str(f), dur or None, dict(params), cfg))
    return Sweep(name=name, description=str(s["description"]),
                 flights=[str(f) for f in flights], duration_s=dur or None, over=over,
                 metrics=metrics, swept=swept, runs=runs)
