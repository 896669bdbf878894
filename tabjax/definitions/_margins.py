"""The margins definition (``sweeps/margins.toml``): the shared ``[base]`` (dtype, horizon,
per-controller settings and fixed leaves) plus the experiments every candidate runs, the
specification each controller must meet (``[spec]``), the search, the sampled forms of the
continuous-time comparators (``[sampled.<controller>]``), limits, the Lyapunov diagnostics'
settings and the check's tolerance. :func:`resolve` returns a :class:`MarginsPlan`."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from tabjax.definitions import _reading as reading, _schema as schema
from tabjax.definitions._schema import check_keys, choice
from tabjax.errors import DefinitionError
from tabjax.model import channel as channel_models, controllers
from tabjax.sim import _experiments as experiments
from tabjax.sim._validation import validate_params

DEFINITION = reading.DEFINITIONS_DIR / "margins.toml"


@dataclasses.dataclass(frozen=True)
class Margin:
    """A perturbation: its leaf, the direction in which it gets worse, its search limit."""

    name: str
    description: str
    leaf: str
    direction: int          # +1: larger is worse, -1: smaller is worse
    limit: float
    unit: str
    relative: bool = True
    integer: bool = False
    sampled: bool = False   # needs the sampled form of continuous-time laws
    stages: tuple = ()      # the input-channel stages it needs on (tabjax.model.channel)
    start: float = None     # where the search starts (None: 1 for ratios, 0 for integers)
    fine_step: bool = False  # runs at the controller's [channel] plant step


FORCE_PATH = ("actuator", "capstan", "play")
CHANNEL = FORCE_PATH + ("sensing",)
STAGES = CHANNEL + ("force_sensing",)  # every stage a margin may run, in the channel's order
MARGINS = (
    Margin("control_period_s", "largest control period T", "timing.control_period_s", +1, 1e-2, "s",
           relative=False, sampled=True),
    Margin("mass_ratio_lower", "smallest true/nominal mass ratio", "plant.m", -1, 1e-3, "ratio"),
    Margin("mass_ratio_upper", "largest true/nominal mass ratio", "plant.m", +1, 1e3, "ratio"),
    Margin("modulus_ratio", "largest true/nominal modulus ratio", "plant.E", +1, 1e8, "ratio"),
    Margin("friction_scale", "largest friction amplitude scale", "friction.amplitude", +1, 1e3, "ratio"),
    Margin("gain_scale_lower", "smallest actuator gain scale k", "actuator.gain", -1, 1e-3, "ratio"),
    Margin("gain_scale_upper", "largest actuator gain scale k", "actuator.gain", +1, 1e3, "ratio"),
    Margin("delay_s", "largest added actuator delay", "actuator.delay_steps", +1, 256, "s",
           relative=False, integer=True, sampled=True),
    # the input channel: the force path's stages on, each neutral (no lag or limit, a
    # straight sheath, no play) but the one whose margin is searched; the sensing margins add the
    # sensing stage (for a continuous-time law, a sampled and held measurement even at N_s = 1)
    Margin("backlash_half_width_N", "largest backlash half-width w (play operator)", "channel.transmission.half_width_N",
           +1, 2.0, "N", relative=False, stages=FORCE_PATH, start=0.0),
    Margin("wrap_angle_rad", "largest sheath wrap angle (capstan, mu_s = 0.1)", "channel.sheath.wrap_rad",
           +1, 4 * math.pi, "rad", relative=False, stages=FORCE_PATH, start=0.0),
    Margin("actuator_time_constant_s", "largest actuator time constant tau_a", "channel.actuator.time_constant_s",
           +1, 1.0, "s", relative=False, stages=FORCE_PATH, start=1e-7, fine_step=True),
    Margin("force_limit_N", "smallest actuator force limit u_max", "channel.actuator.force_limit_N",
           -1, 1e-2, "N", relative=False, stages=FORCE_PATH, start=1e3, fine_step=True),
    Margin("sensing_period_s", "longest tip-sensing period N_s T", "channel.sensing.period_samples",
           +1, 64, "s", relative=False, integer=True, stages=CHANNEL, start=1.0, fine_step=True),
    Margin("sensing_latency_s", "longest tip-sensing latency l T", "channel.sensing.latency_samples",
           +1, 64, "s", relative=False, integer=True, stages=CHANNEL, fine_step=True),
    # the drive-aware TDEs (docs/comparators.md): the noise of the drive-force measurement, and the
    # drive model's time constant as a ratio to its nominal value (tau_hat / tau_a where the margin
    # is given tau_a = the nominal tau_hat: [given] in sweeps/margins.toml)
    Margin("force_noise_std_N", "largest drive-force sensing noise std", "channel.force_sensing.noise_std_N",
           +1, 10.0, "N", relative=False, stages=FORCE_PATH + ("force_sensing",), start=0.0, fine_step=True),
    Margin("drive_time_constant_ratio_lower", "smallest drive-model time-constant ratio tau_hat / tau_a",
           "gains.drive_time_constant_s", -1, 1e-3, "ratio", stages=FORCE_PATH, fine_step=True),
    Margin("drive_time_constant_ratio_upper", "largest drive-model time-constant ratio tau_hat / tau_a",
           "gains.drive_time_constant_s", +1, 1e3, "ratio", stages=FORCE_PATH, fine_step=True),
)
# the channel's leaves at their neutral values: a channel margin's rollouts set all of those of
# its stages, so the channel margins of a controller share three compiled programs (backlash
# and wrap; the actuator's two at the [channel] plant step; the sensing ones)
CHANNEL_NEUTRAL = {"channel.actuator.time_constant_s": 0.0, "channel.actuator.force_limit_N": 0.0,
                   "channel.sheath.wrap_rad": 0.0, "channel.transmission.half_width_N": 0.0,
                   "channel.sensing.period_samples": 1, "channel.sensing.latency_samples": 0,
                   "channel.force_sensing.noise_std_N": 0.0, "channel.force_sensing.quantum_N": 0.0}
BY_NAME = {m.name: m for m in MARGINS}


def fixed_stages(fixed: dict) -> tuple:
    """The stages of CHANNEL whose leaves ``fixed`` ([base.set]) sets: every margin runs them on,
    so that a fixed channel leaf changes every margin (a margin with no channel stages of its own
    runs only these; a channel margin, its own and these)."""
    kinds = {leaf.split(".")[1] for leaf in fixed if leaf.startswith("channel.") and leaf.count(".") >= 2}
    return tuple(n for n in STAGES if channel_models.get(n).kind in kinds)


def stages_for(margin: "Margin", fixed: dict) -> tuple:
    """The channel stages a margin's rollouts run: its own and those of the fixed leaves."""
    extra = fixed_stages(fixed)
    return tuple(n for n in STAGES if n in margin.stages or n in extra)


def applies(margin: "Margin", controller: str) -> bool:
    """Whether ``margin`` is one of ``controller``'s: a gains leaf it has, a drive-force sensing
    margin for a law that reads the drive's force (``requires`` the actuator)."""
    ctrl = controllers.get(controller)
    if margin.leaf.startswith("gains."):
        return margin.leaf.split(".", 1)[1] in ctrl.gains_type._fields
    if "force_sensing" in margin.stages:
        return "actuator" in ctrl.requires
    return True


def swept_fixed(margin: "Margin", fixed: dict):
    """Why ``margin`` is not searched when [base.set] fixes the leaf it sweeps (an absolute
    margin: a ratio margin scales the fixed value instead), or None."""
    if margin.relative or margin.leaf not in fixed:
        return None
    return (f"[base.set] fixes {margin.leaf} = {fixed[margin.leaf]}, the leaf this margin sweeps: not searched "
            "(drop the leaf from [base.set] to search it)")

TOP_KEYS = {"description": str, "controllers": list, "experiments": list, "base": dict, "spec": dict,
            "search": dict, "sampled": dict, "channel": dict, "limits": dict, "lyapunov": dict, "margins": list, "check": dict,
            "quick": dict, "only": dict, "given": dict}
QUICK_DEFAULTS = {"rounds": 1, "final_time_s": 0.0, "probe_step": 0.1}  # final_time_s 0: keep the horizon
# [base] keys of the sweeps that margins does not take: the experiments are a list of their own,
# and the margins perturb the plant and the actuator of each experiment as the paper runs it
# (the channel: its stages turn on by the leaves fixed in [base.set], each margin's own besides)
NOT_BASE_KEYS = ("experiment", "reference", "friction", "disturbance", "sensor_noise", "accel_measurement", "channel")
SPEC_KEYS = {"settling_time_s": (int, float), "overshoot_deg": (int, float), "final_error_deg": (int, float)}
SEARCH_KEYS = {"points": int, "rounds": int, "probe_span": (int, float), "probe_step": (int, float)}
# beyond the first failure the search probes a lattice start (1 + probe_step)^j (every integer, for
# integer margins) up to probe_span x the failing value (in the search coordinate) or the limit
PROBE_DEFAULTS = {"probe_span": 2.0, "probe_step": 0.02}
MAX_PROBE_POINTS = 10**4   # lattice points of one probe (log span / log(1 + step))
CHECK_KEYS = {"tolerance": (int, float)}
LYAP_KEYS = {"eta": (int, float), "after_s": (int, float)}
# the sampled form of a continuous-time comparator: its period, plant step, integrator and horizon
SAMPLED_KEYS = {k: schema.SETTINGS_KEYS[k] for k in ("control_period_s", "plant_step_s", "integrator")}
SAMPLED_KEYS["final_time_s"] = (int, float)
# the input-channel margins of a controller: a plant step of their own for the actuator and
# sensing margins (stiff loops through the actuator's lag and limits need a finer one than the
# paper's) and a horizon for all of them
CHANNEL_KEYS = {"plant_step_s": (int, float), "final_time_s": (int, float)}
MAX_ROUNDS = 100          # refinement rounds: past ~60 a float64 bracket cannot shrink
MAX_DELAY_SAMPLES = 10**5  # the delay margin's search limit [samples]: a buffer of that many per rollout


def check_spec(where: str, table: dict) -> None:
    """A specification table: known keys, each bound a finite number >= 0."""
    check_keys(where, table, SPEC_KEYS)
    for key, value in table.items():
        schema.number(f"{where}.{key}", value, 0)


def check_baseline(where: str, baseline, points: bool = False) -> None:
    """A margins baseline (margins --check): {"tolerance": t in [0, 1), "margins": {controller:
    {margin: number}}}; with ``points`` (the check that reruns them) also {"points": {controller:
    {margin: {"margin": number, "first_fail": number or null, "stable_to": number (axes not
    monotone), "period_s": number (margins in samples)}}}}, as --write-baseline writes it."""
    table = baseline.get("margins") if isinstance(baseline, dict) else None
    tol = baseline.get("tolerance", 0.1) if isinstance(baseline, dict) else None
    if (not isinstance(table, dict) or not schema.finite(tol) or not 0 <= tol < 1
            or not all(isinstance(t, dict) and all(n in BY_NAME and schema.finite(v) for n, v in t.items())
                       for t in table.values())):
        raise DefinitionError(f"{where}: not a margins baseline: "
                              '{"tolerance": t in [0, 1), "margins": {controller: {margin: number}}}')
    if not points:
        return
    pts = baseline.get("points")
    if pts is None:
        raise DefinitionError(f"{where}: has no deciding points (\"points\"): write it again with "
                              "--write-baseline, or compare margins by a new search with --check --full")

    def entry_ok(name, e):
        return (name in BY_NAME and isinstance(e, dict) and schema.finite(e.get("margin"))
                and all(e.get(k) is None or schema.finite(e[k]) for k in ("first_fail", "stable_to"))
                and (not BY_NAME[name].integer or (schema.finite(e.get("period_s")) and e["period_s"] > 0)))

    if not isinstance(pts, dict) or not all(isinstance(t, dict) and all(entry_ok(n, e) for n, e in t.items())
                                            for t in pts.values()):
        raise DefinitionError(f'{where}: "points" must be {{controller: {{margin: {{"margin": number, "first_fail": '
                              'number or null, "period_s": number (margins in samples)}}}}')


def check_limit(margin: "Margin", value, period_s: float) -> float:
    """A margin's search limit: beyond the start in the margin's direction (an integer number of
    samples for the delay)."""
    where = f"limits.{margin.name}"
    if margin.integer:
        return schema.integer(where, value, 1, MAX_DELAY_SAMPLES, f"samples of {margin.unit} delay")
    start = period_s if margin.name == "control_period_s" else (1.0 if margin.start is None else margin.start)
    limit = schema.number(where, value, 0, lo_open=True)
    if (limit - start) * margin.direction <= 0:
        raise DefinitionError(f"{where}: must be {'>' if margin.direction > 0 else '<'} {start:g} "
                              f"({margin.description}, searched from {start:g}), got {limit:g}")
    return limit


@dataclasses.dataclass
class MarginsPlan:
    """A resolved margins definition."""

    definition: dict
    source: str
    controllers: list
    experiments: list
    final_time_s: float
    dtype: str
    specs: dict             # controller -> {metric: bound}
    points: int
    rounds: int
    settings: dict          # controller -> Settings (their own loop)
    sampled: dict           # controller -> Settings (sampled form, for T and delay)
    sampled_tf: dict        # controller -> horizon of the sampled form's margins [s]
    fixed: dict             # controller -> {leaf: value}
    limits: dict            # margin -> limit override
    lyapunov: dict
    margins: list
    tolerance: float
    quick: bool
    probe_span: float = PROBE_DEFAULTS["probe_span"]   # probe up to span x the first failure (1: no probe)
    probe_step: float = PROBE_DEFAULTS["probe_step"]   # relative spacing of the probe's lattice
    channel_settings: dict = dataclasses.field(default_factory=dict)  # controller -> Settings of its channel margins
    channel_tf: dict = dataclasses.field(default_factory=dict)        # controller -> their horizon [s]
    only: dict = dataclasses.field(default_factory=dict)              # controller -> the margins it is searched on
    given: dict = dataclasses.field(default_factory=dict)             # controller -> margin -> {leaf: value}

    def fixed_for(self, controller: str, margin: str = "") -> dict:
        """The leaves fixed for ``controller``'s ``margin``: [base.set]'s, then [given]'s for it."""
        return {**self.fixed.get(controller, {}), **self.given.get(controller, {}).get(margin, {})}


def resolve(path: Path = DEFINITION, *, quick: bool = False, overrides=()) -> MarginsPlan:
    """Parse and validate margins.toml (one-line DefinitionError on bad input)."""
    source, d = reading.read(path, overrides)
    return reading.in_source(source, _resolve, source, d, quick)


def _resolve(source, d, quick) -> MarginsPlan:
    check_keys("top level", d, TOP_KEYS)
    ctrls = schema.controller_names(d)
    exps = d.get("experiments", ["tracking_step"])
    if not isinstance(exps, list) or not exps:
        raise DefinitionError("experiments: name at least one experiment")
    for e in exps:
        choice("experiments", e, list(experiments.EXPERIMENTS))
    quick_cfg = schema.quick_table(d, QUICK_DEFAULTS, zero_allowed=("final_time_s",))  # 0: keep
    base = schema.parse_base(d, quick_final_time_s=quick_cfg["final_time_s"] or None if quick else None,
                             exclude=NOT_BASE_KEYS)
    tf, dtype = base.final_time_s, base.dtype
    specs = _specs(d, ctrls)
    points, rounds, probe_span, probe_step = _search(d, quick_cfg if quick else None, quick_cfg)
    settings, sampled, fixed, sampled_tf = _controller_settings(d, ctrls, base, exps, tf, dtype)
    channel_settings, channel_tf = _channel_settings(d, ctrls, settings, tf)
    limits = _limits(d, ctrls, settings, sampled)
    names = schema.names_list("margins", d.get("margins", [m.name for m in MARGINS]), list(BY_NAME), "margin")
    only = _only(d, ctrls, names)
    given = _given(d, ctrls, fixed, settings, exps, tf)
    lyap = schema.section(d, "lyapunov", LYAP_KEYS)
    for key, value in lyap.items():
        schema.number(f"lyapunov.{key}", value, 0)
    check = schema.section(d, "check", CHECK_KEYS)
    if "tolerance" in check:
        schema.number("check.tolerance", check["tolerance"], 0, 1)
    return MarginsPlan(d, source, ctrls, exps, tf, dtype, specs, points, rounds, settings, sampled, sampled_tf, fixed, limits,
                {"eta": float(lyap.get("eta", 0.01)), "after_s": float(lyap.get("after_s", 1.0))},
                [BY_NAME[n] for n in names], float(check.get("tolerance", 0.1)), quick, probe_span, probe_step,
                channel_settings, channel_tf, only, given)


def _specs(d: dict, ctrls: list) -> dict:
    """Each controller's [spec]: the shared bounds, then its own [spec.<c>]."""
    spec_table = d.get("spec", {})
    specs = {}
    base_spec = {k: v for k, v in spec_table.items() if not isinstance(v, dict)}
    check_spec("spec", base_spec)
    for c in ctrls:
        own = spec_table.get(c, {})
        if not isinstance(own, dict):
            raise DefinitionError(f"spec.{c}: must be a table")
        check_spec(f"spec.{c}", own)
        specs[c] = {**base_spec, **own}
    for key in spec_table:
        if isinstance(spec_table[key], dict):
            choice("spec", key, list(controllers.CONTROLLERS))
    return specs


def _search(d: dict, quick, quick_cfg: dict) -> tuple:
    """``[search]``: (points, rounds, probe_span, probe_step), capped by [quick] when ``quick``
    (the [quick] table, or None) is given."""
    search = schema.section(d, "search", SEARCH_KEYS)
    points, rounds = search.get("points", 8), search.get("rounds", 3)
    if points < 2 or rounds < 1:
        raise DefinitionError(f"search: points must be >= 2 and rounds >= 1, got {points}, {rounds}")
    schema.integer("search.points", points, 2, schema.MAX_POINTS, "candidates per round")
    schema.integer("search.rounds", rounds, 1, MAX_ROUNDS, "refinement rounds")
    probe_span = schema.number("search.probe_span", search.get("probe_span", PROBE_DEFAULTS["probe_span"]))
    probe_step = schema.number("search.probe_step", search.get("probe_step", PROBE_DEFAULTS["probe_step"]))
    if not probe_span >= 1.0 or not 0.0 < probe_step <= 1.0:
        raise DefinitionError(f"search: probe_span must be >= 1 (1: no probe) and probe_step in (0, 1], "
                              f"got {probe_span:g}, {probe_step:g}")
    if not 0.0 < quick_cfg["probe_step"] <= 1.0:
        raise DefinitionError(f"quick.probe_step: must be in (0, 1], got {quick_cfg['probe_step']:g}")
    if math.log(probe_span) / math.log1p(probe_step) > MAX_PROBE_POINTS:
        raise DefinitionError(f"search: probe_span {probe_span:g} in steps of {probe_step:g} is more than "
                              f"{MAX_PROBE_POINTS} candidates per probe; take a larger probe_step or a smaller span")
    if quick is not None:
        rounds = min(rounds, int(quick_cfg["rounds"]))
        probe_step = max(probe_step, float(quick_cfg["probe_step"]))
    return points, rounds, probe_span, probe_step


def _controller_settings(d: dict, ctrls: list, base, exps: list, tf: float, dtype: str) -> tuple:
    """Per controller: its settings, its sampled form (a continuous law's [sampled.<c>]) and that
    form's horizon, and its fixed leaves (``[base.set]``), each checked on a built rollout."""
    settings, sampled, fixed, sampled_tf = {}, {}, {}, {}
    for key in d.get("sampled", {}):
        choice("sampled", key, list(controllers.CONTROLLERS))
    for c in ctrls:
        settings[c] = base.settings(c)
        table = d.get("sampled", {}).get(c)
        if settings[c].loop == "sampled":
            sampled[c] = settings[c]
        elif table is not None:
            check_keys(f"sampled.{c}", table, SAMPLED_KEYS)
            schema.check_settings(f"sampled.{c}", table)
            if "control_period_s" not in table:
                raise DefinitionError(f"sampled.{c}: missing key 'control_period_s' (the sampled form's period [s])")
            sampled[c] = experiments.Settings(float(table["control_period_s"]),
                                              float(table.get("plant_step_s", table["control_period_s"])),
                                              table.get("integrator", "semi_implicit_euler"), "sampled", dtype)
            if "final_time_s" in table:
                sampled_tf[c] = min(schema.positive(f"sampled.{c}.final_time_s", table["final_time_s"]), tf)
            schema.check_steps(f"sampled.{c}", sampled_tf.get(c, tf), sampled[c])
            try:
                experiments.build(experiments.batch_structure(exps), c, sampled[c], final_time_s=sampled_tf.get(c, tf))
            except ValueError as exc:
                raise DefinitionError(f"sampled.{c}: {exc}") from None
        fixed[c] = base.fixed_for(c)
        # the studies set them on each candidate's parameters: a bad leaf is refused here, once
        schema.check_steps(f"base.settings.{c}", tf, settings[c])
        with_fixed = schema.apply_fixed("base.set", experiments.build(
            experiments.batch_structure(exps), c, settings[c], final_time_s=tf, channel=fixed_stages(fixed[c]) or None)[1],
            fixed[c])
        try:  # in range (the lines are sized from the fixed values when the margins run)
            validate_params(with_fixed)
        except ValueError as exc:
            raise DefinitionError(f"base.set ({c}): {exc}") from None
    return settings, sampled, fixed, sampled_tf


def _channel_settings(d: dict, ctrls: list, settings: dict, tf: float) -> tuple:
    """``[channel.<c>]``: the plant step and horizon of the channel margins per controller."""
    channel_settings, channel_tf = {}, {}
    for key in d.get("channel", {}):
        choice("channel", key, list(controllers.CONTROLLERS))
    for c in ctrls:
        table = d.get("channel", {}).get(c, {})
        check_keys(f"channel.{c}", table, CHANNEL_KEYS)
        step = schema.positive(f"channel.{c}.plant_step_s", table.get("plant_step_s", settings[c].plant_step_s))
        try:
            experiments.substeps_for(settings[c].control_period_s, step)
        except ValueError as exc:
            raise DefinitionError(f"channel.{c}.{exc}") from None
        channel_settings[c] = dataclasses.replace(settings[c], plant_step_s=step)
        if "final_time_s" in table:
            channel_tf[c] = min(schema.positive(f"channel.{c}.final_time_s", table["final_time_s"]), tf)
        schema.check_steps(f"channel.{c}", channel_tf.get(c, tf), channel_settings[c])
    return channel_settings, channel_tf


def _limits(d: dict, ctrls: list, settings: dict, sampled: dict) -> dict:
    """``[limits]``: each margin's search limit, checked at the longest and shortest period."""
    limits = dict(d.get("limits", {}))
    for key, value in limits.items():
        choice("limits", key, list(BY_NAME))
        periods = [(sampled.get(c) or settings[c]).control_period_s for c in ctrls]
        for period in (max(periods), min(periods)):  # the search starts from each controller's own
            limits[key] = check_limit(BY_NAME[key], value, period)
    return limits


def _only(d: dict, ctrls: list, names: list) -> dict:
    """``[only]``: the margins a controller of this run is searched on (others ignored)."""
    only = {}
    for key, listed in d.get("only", {}).items():  # (a controller not in this run is ignored)
        choice("only", key, list(controllers.CONTROLLERS))
        margins_listed = schema.names_list(f"only.{key}", listed, list(BY_NAME), "margin")
        if key in ctrls:
            only[key] = [m for m in margins_listed if m in names]
    return only


def _given(d: dict, ctrls: list, fixed: dict, settings: dict, exps: list, tf: float) -> dict:
    """``[given.CONTROLLER.MARGIN]``: leaves fixed for one margin, each checked on a built rollout."""
    given = {}
    for key, tables in d.get("given", {}).items():  # [given.CONTROLLER.MARGIN]: leaves fixed for one margin
        choice("given", key, list(controllers.CONTROLLERS))
        if not isinstance(tables, dict):
            raise DefinitionError(f"given.{key}: must be a table of margins")
        for margin, leaves in tables.items():
            choice(f"given.{key}", margin, list(BY_NAME))
            if not isinstance(leaves, dict):
                raise DefinitionError(f"given.{key}.{margin}: must be a table of leaf = value")
            if key not in ctrls:
                continue
            both = {**fixed[key], **leaves}
            with_given = schema.apply_fixed(f"given.{key}.{margin}", experiments.build(
                experiments.batch_structure(exps), key, settings[key], final_time_s=tf,
                channel=fixed_stages(both) or None)[1], both)
            try:
                validate_params(with_given)
            except ValueError as exc:
                raise DefinitionError(f"given.{key}.{margin}: {exc}") from None
            given.setdefault(key, {})[margin] = dict(leaves)
    return given
