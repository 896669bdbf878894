"""The paper's five claims, judged from measured metrics and trajectories.

Thresholds (stated so that a reader can disagree with them):
- "reaches the target / converges within 3 s": settling_time_s <= 3 (band 0.3 deg);
- "without overshoot": overshoot_deg <= 0.05 deg (step); "without oscillation": the error
  changes sign at most 0 times outside a 0.01 deg dead band after t = 0;
- "no residual error": final_error_deg <= 0.01 and max_error_after_3s_deg <= 0.3 (the band);
- a comparator "takes longer to be steady" when its settling time exceeds the proposed
  controller's, and shows "oscillation or residual error" when its error changes sign (dead band
  0.01 deg) or overshoots by more than 0.05 deg, or its final error exceeds 0.01 deg;
- "oscillates near a friction switch": the error changes sign at least twice within 2 s after it
  (dead band 0.01 deg); "responds much more slowly": settling time at least twice the proposed one;
- disturbance: disturbance_peak_deg < 1 and disturbance_recovery_s <= 2.
A rollout whose status is not ``ok`` (diverged, left the model, non-finite) is named with its
status; the metrics it never reached (settling, overshoot, final error...) are NaN, so it meets no
claim of the proposed controller's, and a failed comparator counts as never steady.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

DEAD_BAND_DEG = 0.01
SWITCH_TIMES_S = (6.28, 12.56)


class Claim(NamedTuple):
    """number, the claim's text, verdict ('reproduced', 'partly reproduced', 'not reproduced',
    'not assessed') and the measured evidence."""

    number: int
    text: str
    verdict: str
    evidence: str


def sign_changes(error_deg, dead_band_deg: float = DEAD_BAND_DEG) -> int:
    """Number of sign changes of the error, ignoring samples within the dead band."""
    e = np.asarray(error_deg, float)
    signs = np.sign(e[np.abs(e) > dead_band_deg])
    return int(np.count_nonzero(np.diff(signs)))


def _window(traj, start, stop):
    t = traj["t"]
    mask = (t >= start) & (t < stop)
    return traj["error_deg"][mask]


def _verdict(flags) -> str:
    flags = list(flags)
    if all(flags):
        return "reproduced"
    return "partly reproduced" if any(flags) else "not reproduced"


def _valid(row: dict) -> bool:
    return row.get("status", "ok") == "ok"


def _failed(row: dict) -> str:
    """" (STATUS: nan = never reached)" for a rollout that failed, else ""."""
    return "" if _valid(row) else f" ({row['status'].upper()}: nan = never reached)"


def evaluate(metrics: dict, trajectories: dict, final_time_s: float = 20.0) -> list[Claim]:
    """Judge the five claims. metrics[experiment][controller] holds the metrics of
    :mod:`tabjax.sim._metrics` (and ``status``, "ok" if absent); trajectories[experiment][controller]
    holds arrays t, error_deg (decimated)."""
    m, tr = metrics, trajectories
    claims = []

    a = m["tracking_step"]["afsmc"]
    osc = sign_changes(tr["tracking_step"]["afsmc"]["error_deg"])
    ok = [a["settling_time_s"] <= 3.0 and _valid(a), a["overshoot_deg"] <= 0.05 and _valid(a), osc == 0 and _valid(a)]
    claims.append(Claim(1, "Proposed controller, step: reaches the target within 3 s, without overshoot or oscillation.",
                        _verdict(ok), f"settling {a['settling_time_s']:.3f} s, overshoot {a['overshoot_deg']:.2g} deg, "
                                      f"{osc} error sign changes{_failed(a)}"))

    parts, flags = [], []
    for exp in ("tracking_sine", "tracking_triangle"):
        a = m[exp]["afsmc"]
        osc = sign_changes(tr[exp]["afsmc"]["error_deg"])
        flags += [f and _valid(a) for f in (a["settling_time_s"] <= 3.0, osc == 0, a["final_error_deg"] <= 0.01,
                                            a["max_error_after_3s_deg"] <= 0.3)]
        parts.append(f"{exp}: settling {a['settling_time_s']:.3f} s, {osc} sign changes, final error "
                     f"{a['final_error_deg']:.2g} deg, max error after 3 s {a['max_error_after_3s_deg']:.3g} deg{_failed(a)}")
    claims.append(Claim(2, "Proposed controller, sine and triangle: error converges within 3 s, no overshoot or residual error.",
                        _verdict(flags), "; ".join(parts)))

    parts, flags = [], []
    for exp in ("tracking_step", "tracking_sine", "tracking_triangle"):
        ref = m[exp]["afsmc"]["settling_time_s"]
        for ctrl in ("pid", "smpi", "lqr"):
            c = m[exp][ctrl]
            osc = sign_changes(tr[exp][ctrl]["error_deg"])
            slower = c["settling_time_s"] > ref or not _valid(c)
            rough = osc > 0 or c.get("overshoot_deg", 0.0) > 0.05 or c["final_error_deg"] > 0.01 or not _valid(c)
            flags.append(slower and rough)
            parts.append(f"{exp}/{ctrl}: settling {c['settling_time_s']:.2f} s vs {ref:.2f} s "
                         f"({'longer' if slower else 'NOT longer'}), {osc} sign changes, final error "
                         f"{c['final_error_deg']:.2g} deg ({'oscillation/residual' if rough else 'clean'}){_failed(c)}")
    claims.append(Claim(3, "Comparators take longer to be steady and show oscillation and/or residual error.",
                        _verdict(flags), "; ".join(parts)))

    vf = m["varying_friction"]
    a = vf["afsmc"]
    flags = [a["final_error_deg"] <= 0.01 and _valid(a), a["max_error_after_3s_deg"] <= 0.3 and _valid(a)]
    parts = [f"afsmc: final error {a['final_error_deg']:.2g} deg, max error after 3 s {a['max_error_after_3s_deg']:.3g} deg"
             f"{_failed(a)}"]
    for ctrl in ("pid", "smpi"):
        counts = [sign_changes(_window(tr["varying_friction"][ctrl], ts, ts + 2.0)) for ts in SWITCH_TIMES_S]
        peaks = [float(np.max(np.abs(_window(tr["varying_friction"][ctrl], ts, ts + 2.0)), initial=0.0)) for ts in SWITCH_TIMES_S]
        flags.append(all(c >= 2 for c in counts))
        parts.append(f"{ctrl}: sign changes within 2 s of 6.28/12.56 s: {counts[0]}/{counts[1]}, peak |e| "
                     f"{peaks[0]:.3g}/{peaks[1]:.3g} deg{_failed(vf[ctrl])}")
    lqr, ref = vf["lqr"]["settling_time_s"], a["settling_time_s"]
    flags.append(lqr >= 2 * ref or not _valid(vf["lqr"]))
    parts.append(f"lqr: settling {lqr:.2f} s vs {ref:.2f} s{_failed(vf['lqr'])}")
    claims.append(Claim(4, "Varying friction: the proposed controller tracks without steady-state error; PID/SMPI oscillate "
                           "near 6.28 s and 12.56 s; LQR responds much more slowly.", _verdict(flags), "; ".join(parts)))

    d = m["disturbance"]["afsmc"]
    if final_time_s < 13.0:
        claims.append(Claim(5, "Disturbance: the proposed controller's error stays below 1 deg and returns to zero within 2 s.",
                            "not assessed", f"the run ended at {final_time_s:g} s, before the disturbance window"))
    else:
        flags = [d["disturbance_peak_deg"] < 1.0 and _valid(d), d["disturbance_recovery_s"] <= 2.0 and _valid(d)]
        claims.append(Claim(5, "Disturbance: the proposed controller's error stays below 1 deg and returns to zero within 2 s.",
                            _verdict(flags), f"peak {d['disturbance_peak_deg']:.3g} deg, recovery {d['disturbance_recovery_s']:.3g} s"
                            f"{_failed(d)}; "
                            + ", ".join(f"{c}: peak {m['disturbance'][c]['disturbance_peak_deg']:.3g} deg, recovery "
                                        f"{m['disturbance'][c]['disturbance_recovery_s']:.3g} s{_failed(m['disturbance'][c])}"
                                        for c in ("pid", "smpi", "lqr"))))
    return claims


def to_markdown(claims: list[Claim], header: str = "") -> str:
    """claims.md: one section per claim with its verdict and evidence."""
    lines = ["# The paper's claims, reproduced or not", ""]
    if header:
        lines += [header, ""]
    lines += ["| # | verdict | claim |", "|---|---|---|"]
    lines += [f"| {c.number} | **{c.verdict}** | {c.text} |" for c in claims]
    lines.append("")
    for c in claims:
        lines += [f"## Claim {c.number}: {c.verdict}", "", c.text, "", "Measured:", ""]
        lines += [f"- {part}" for part in c.evidence.split("; ")]
        lines.append("")
    lines.append("Thresholds are stated in `tabjax/report/claims.py`.")
    return "\n".join(lines) + "\n"
