"""The units a sweep's run executes: a job's rows (all of them, or one friction family's) as a
job of its own (:class:`Unit`, made by :func:`tabjax.studies.sweep.split_plan`), and the short
hash of a split plan's units that a run's state keeps (:func:`layout`)."""
from __future__ import annotations

import dataclasses
import hashlib
from typing import Optional

import numpy as np

from tabjax.definitions._sweep import Job


@dataclasses.dataclass
class Unit(Job):
    """What a run executes of a job: the job's rows ``source_rows`` (None: all of them) of the
    job whose index is ``source``, as a Job of its own (:func:`tabjax.studies.sweep.split_plan`)."""

    source: int = 0
    source_rows: Optional[np.ndarray] = None


def unit_of(job: Job, source: int, source_rows: Optional[np.ndarray] = None, **changes) -> Unit:
    """``job`` (with ``changes``) as the unit of job ``source``'s rows ``source_rows``."""
    values = {f.name: getattr(job, f.name) for f in dataclasses.fields(Job)}
    return Unit(**{**values, **changes}, source=source, source_rows=source_rows)


def job_of(unit: Job, **changes) -> Job:
    """A unit (with ``changes``) as a job of its own."""
    values = {f.name: getattr(unit, f.name) for f in dataclasses.fields(Job)}
    return Job(**{**values, **changes})


def source_of(job: Job) -> tuple[int, Optional[np.ndarray]]:
    """(the index of the job whose rows ``job`` computes, those rows or None for all)."""
    return (job.source, job.source_rows) if isinstance(job, Unit) else (job.index, None)


def is_split(plan) -> bool:
    """True when some job of ``plan`` runs as units of one friction family each."""
    return any(source_of(job)[1] is not None for job in plan.jobs)


def layout(plan) -> str | None:
    """A split plan's units (job, family, rows) as a short hash, kept in the run's state so that
    chunks of another split are never reused; None for a plan that is not split."""
    if not is_split(plan):
        return None

    text = ";".join(f"{source_of(j)[0]}:{j.cfg.friction_family}:{j.size}" for j in plan.jobs)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
