"""The margins' bracket search along one axis (:func:`search`), in NumPy: batched grid
refinement from a passing start towards a limit, then a probe beyond the first failure on a
lattice that does not depend on the grid (:mod:`tabjax.studies.margins` explains why)."""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from tabjax.definitions._margins import PROBE_DEFAULTS


class Bracket(NamedTuple):
    """What :func:`search` found along one axis, in the search's coordinate until
    :func:`along_axis` maps it to the margin's units."""
    margin: Optional[float]          # the largest passing value (None: fails at the nominal value)
    first_fail: Optional[float]      # the first failure beyond it (None: passes up to the limit)
    earliest_fail: Optional[float]   # the first failure anywhere (below ``margin``: not monotone)
    fails_at_nominal: bool
    beyond_limit: bool               # passes up to the limit searched
    non_monotone: bool               # a failure below the margin, a recovery after it
    probed_to: Optional[float]       # how far beyond the first failure the probe looked
    limit: float
    tested: list                     # (value, passes) in the order tested
    points: list                     # {value, passes, phase, decided_by}, in order along the axis


def _grid(lo: float, hi: float, points: int, integer: bool, log: bool):
    if integer:
        vals = np.unique(np.round(np.linspace(lo, hi, points + 1)[1:]).astype(int))
        return vals[vals > lo]
    if log:
        return np.geomspace(lo, hi, points + 1)[1:]
    return np.linspace(lo, hi, points + 1)[1:]


def _lattice(start: float, limit: float, after: float, until: float, step: float, integer: bool, log: bool):
    """The probe's candidates in (after, until]: start (1 + step)^j on log axes, every integer on
    integer axes, start + j step (limit - start) otherwise; the same whatever the grid."""
    if integer:
        return np.arange(int(np.floor(after)) + 1, int(np.floor(until + 1e-9)) + 1).astype(float)
    if log:
        r = np.log1p(step)
        j = np.arange(int(np.floor(np.log(after / start) / r)), int(np.ceil(np.log(until / start) / r)) + 1)
        vals = start * np.exp(r * j)
    else:
        width = step * (limit - start)
        j = np.arange(int(np.floor((after - start) / width)), int(np.ceil((until - start) / width)) + 1)
        vals = start + width * j
    return vals[(vals > after * (1 + 1e-12)) & (vals <= until * (1 + 1e-12))]


def _call(evaluate, values):
    """``evaluate(values)``: a bool array, or (bools, one decision per value)."""
    out = evaluate(values)
    ok, info = out if isinstance(out, tuple) else (out, None)
    ok = np.asarray(ok, bool)
    return ok, list(info) if info is not None else [None] * len(ok)


def _bracket(tested: list) -> tuple:
    """(the largest pass, the first failure beyond it or None) of the (value, passes, ...) tested."""
    lo = max(x for x, ok, *_ in tested if ok)
    fails = [x for x, ok, *_ in tested if not ok and x > lo]
    return lo, (min(fails) if fails else None)


def _untested(tested: list, cands) -> np.ndarray:
    """The candidates not yet tested (to a relative 1e-12)."""
    seen = np.array([x for x, *_ in tested])
    return np.array([c for c in cands if not np.any(np.abs(seen - c) <= 1e-12 * max(abs(c), 1e-300))])


def _result(tested: list, start: float, limit: float, probed_to=None) -> Bracket:
    """:func:`search`'s answer from the (value, passes, decided_by, phase) tested."""
    ok_any = any(ok for _, ok, *_ in tested)
    lo, hi = _bracket(tested) if ok_any else (None, float(start))
    fails = [x for x, ok, *_ in tested if not ok]
    earliest = min(fails) if fails else None
    pts = sorted(tested, key=lambda t: t[0])
    return Bracket(margin=lo, first_fail=hi, earliest_fail=earliest, fails_at_nominal=not ok_any,
                   beyond_limit=ok_any and hi is None,
                   non_monotone=bool(ok_any and earliest is not None and earliest < lo),
                   probed_to=probed_to, limit=float(limit), tested=[(x, ok) for x, ok, *_ in tested],
                   points=[{"value": x, "passes": ok, "phase": ph, "decided_by": info} for x, ok, info, ph in pts])


PROBE_ROUNDS = 64  # at most this many probes (each moves the bracket outwards, so a few suffice)


def search(evaluate, start: float, limit: float, points: int, rounds: int, integer: bool = False,
           probe_span: float = PROBE_DEFAULTS["probe_span"], probe_step: float = PROBE_DEFAULTS["probe_step"]) -> Bracket:
    """Grid refinement from ``start`` (must pass) towards ``limit``: ``rounds`` grids of ``points``
    candidates between the largest pass and the first failure beyond it, then (``probe_span`` > 1)
    the :func:`_lattice` beyond that failure up to ``probe_span`` times it; a pass there moves the
    bracket (narrowed to one lattice step if wider than ``points`` of them, then refined by
    max(1, rounds - 1) grids) and the probe goes on, until it finds no pass. ``evaluate(values)``
    gives bools, or (bools, what decided each). Returns ``margin`` (the largest pass: every tested
    point beyond it fails), ``first_fail`` beyond it (None: ``beyond_limit``), ``earliest_fail``,
    ``non_monotone`` (a pass beyond a failure), ``probed_to``, ``limit``, ``tested`` ((value,
    passes) as evaluated) and ``points`` (in order along the axis: value, passes, phase,
    decided_by). Where pass/fail is monotone this is the plain grid refinement's answer."""
    tested = []  # (value, passes, decided_by, phase)

    def run(cands, phase):
        ok, info = _call(evaluate, np.asarray(cands))
        tested.extend(zip(map(float, cands), map(bool, ok), info, [phase] * len(ok)))
        return ok

    bracket = lambda: _bracket(tested)
    untested = lambda cands: _untested(tested, cands)
    if not run(np.array([start]), "nominal")[0]:
        return _result(tested, start, limit)
    log = not integer and start > 0
    lo, hi = float(start), float(limit)
    for _ in range(rounds):
        cands = _grid(lo, hi, points, integer, log)
        if len(cands) == 0:
            break
        run(cands, "bracket")
        lo, first = bracket()
        if first is None:
            break
        hi = first
        if integer and hi - lo <= 1:
            break
    lattice = lambda after, until: untested(_lattice(start, limit, after, until, probe_step, integer, log))
    grow = lambda x, f: x * f if log else start + f * (x - start)  # f times as far out

    def wider(lo, hi, steps):  # the bracket spans more than ``steps`` steps of the lattice
        if log:
            return hi > lo * (1 + probe_step) ** steps
        return hi - lo > steps * (1 if integer else probe_step * (limit - start))

    probed_to = None
    for _ in range(PROBE_ROUNDS if probe_span > 1 else 0):
        lo, hi = bracket()
        if hi is None:
            break
        if any(x < lo for x, ok, *_ in tested if not ok):
            # not monotone: narrow a bracket wider than points lattice steps to one step, then
            # refine it, so that the margin's resolution does not depend on where the grid landed
            while wider(lo, hi, points) and len(inner := lattice(lo, hi * (1 - 1e-9))):
                run(inner, "probe")
                lo, hi = bracket()
            for _ in range(max(1, rounds - 1)):
                lo, hi = bracket()
                if hi is None or (integer and hi - lo <= 1):
                    break
                cands = untested(_grid(lo, hi, points, integer, log))
                if len(cands) == 0:
                    break
                run(cands, "refine")
            lo, hi = bracket()
            if hi is None:
                break
        # the lattice up to span x the failure beyond the margin (not the earliest failure, which
        # a grid may or may not have found): islands within that span of each other are all found
        until = min(float(limit), grow(hi, probe_span))
        probed_to = until if probed_to is None else max(probed_to, until)
        beyond = lattice(hi, until)
        if len(beyond) == 0 or not run(beyond, "probe").any():
            break
    return _result(tested, start, limit, probed_to)


def along_axis(res: Bracket, f) -> Bracket:
    """``res`` with every value mapped by ``f`` (search coordinate -> the margin's units; the
    points stay in order from the nominal value outwards)."""
    g = lambda v: None if v is None else f(v)
    points = [{**p, "value": f(p["value"])} for p in res.points]
    return res._replace(margin=g(res.margin), first_fail=g(res.first_fail), earliest_fail=g(res.earliest_fail),
                        probed_to=g(res.probed_to), limit=g(res.limit),
                        tested=[(f(v), ok) for v, ok in res.tested], points=points)
