"""Progress a person can read (tabjax._util.progress): a tqdm bar with the rollouts done, the
rate and an ETA, redrawn while a long call runs, on only where stderr is a terminal unless
--progress (or TABJAX_PROGRESS) asks; without a bar the commands print the lines they always
printed. The bar is closed, and its thread stopped, however a run ends."""
import io
import re
import threading
import time

import pytest

from tabjax import cli
from tabjax._util import progress
from tabjax.studies import compare, margins, _run_state as run_state, sweep, tune, worst
from definition_files import edit
from sweep_helpers import TINY, write

# pid only, a short horizon: 24 rollouts that compile and run in seconds
FAST = edit(TINY, {"controllers": ["pid"], "base.final_time_s": 0.05})
# one job of 2048 rollouts on one device: two compiled calls of 1024 rows in its one chunk
TWO_CALLS = edit(FAST, {"axis": [{"leaf": "friction.amplitude", "linspace": [0.0, 3.0, 2048]}]})


class Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


def _live_threads():
    return [t for t in threading.enumerate() if t.name == progress.THREAD_NAME and t.is_alive()]


@pytest.fixture(autouse=True)
def no_env(monkeypatch):
    monkeypatch.delenv(progress.ENV, raising=False)


# ----------------------------------------------------------------------------- enabled()

@pytest.mark.parametrize("tty", [False, True])
def test_the_flag_beats_the_terminal(monkeypatch, tty):
    monkeypatch.setattr("sys.stderr", Stream(tty))
    assert progress.enabled(True) is True and progress.enabled(False) is False
    assert progress.enabled(None) is tty and progress.enabled() is tty   # the default: a terminal or not


def test_the_environment_decides_where_no_flag_does(monkeypatch):
    monkeypatch.setattr("sys.stderr", Stream(False))
    monkeypatch.setenv(progress.ENV, "1")
    assert progress.enabled(None) is True and progress.enabled(False) is False
    monkeypatch.setattr("sys.stderr", Stream(True))
    monkeypatch.setenv(progress.ENV, "0")
    assert progress.enabled(None) is False and progress.enabled(True) is True
    monkeypatch.setenv(progress.ENV, "maybe")   # not a yes or a no: the terminal decides
    assert progress.enabled(None) is True


def test_rates_read_as_words():
    assert progress.rate_text(None, "rollout") == "? rollouts/s"
    assert progress.rate_text(420.4, "rollout") == "420 rollouts/s"
    assert progress.rate_text(3.214, "step") == "3.21 steps/s"
    assert progress.rate_text(0.08, "step") == "12.5 s/step"


# ----------------------------------------------------------------------------- the bar

def test_a_disabled_bar_draws_nothing_and_prints_lines(capsys):
    with progress.Progress(10, enabled=False) as bar:
        bar.begin(5.0, "k", "call 1/2")
        bar.end(5)
        bar.set_postfix_str("x")
        bar.write("a message")
    err = capsys.readouterr().err
    assert err == "a message\n" and not _live_threads()


class Clock:
    """Seconds that pass only when the test says so (the bar's ``clock``)."""

    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now

    def advance(self, seconds):
        self.now += seconds


def test_the_bar_shows_done_of_total_the_rate_and_the_eta():
    out, clock = Stream(False), Clock()
    with progress.Progress(4096, desc="demo", enabled=True, file=out, clock=clock) as bar:
        for k in range(4):
            bar.begin(1024.0, "pid", f"call {k + 1}/4")
            clock.advance(0.5)                   # 1024 rollouts in 0.5 s
            bar.end(1024)
        bar.write("a message")
    text = out.getvalue()
    last = text.rsplit("\r", 1)[-1]
    assert last.startswith("demo: 100%") and "4096/4096 rollouts [00:02<00:00, 2048 rollouts/s" in last, last
    assert "a message\n" in text and "<?" in text and "1024/4096 rollouts [00:00<00:01, 2048 rollouts/s" in text
    assert text.endswith("\n") and not _live_threads()   # no ETA first, then 3072 / 2048 = 1.5 s


def _frames(text):
    return [frame for frame in text.split("\r") if frame]


def test_the_bar_is_redrawn_while_a_long_call_runs():
    """What the redraw thread draws every ``refresh_s`` while a call runs: the elapsed time and
    the ETA move on the bar's clock, with no update (the thread's redraw, called here at known
    times); the thread itself redraws without an update."""
    out, clock = Stream(False), Clock()
    with progress.Progress(5, unit="step", desc="slow", enabled=True, file=out, refresh_s=0.05, clock=clock) as bar:
        bar.begin(1.0, "step", "step 1")
        clock.advance(0.5)
        bar.end(1)                           # 0.5 s a step: 4 x 0.5 = 2 s left
        bar.begin(1.0, "step", "step 2")
        drawn = []
        for _ in range(8):                   # a compiled call that runs long: no update arrives
            clock.advance(0.25)              # (binary fractions: the times are exact)
            bar._redraw()                    # the thread's redraw, at a known time
            drawn.append(_frames(out.getvalue())[-1])
        # and the thread redraws on its own (the clock stands still: the same frame again)
        frames = len(_frames(out.getvalue()))
        give_up = time.monotonic() + 30.0
        while len(_frames(out.getvalue())) == frames and time.monotonic() < give_up:
            time.sleep(0.01)
        assert len(_frames(out.getvalue())) > frames, "the thread did not redraw"
        bar.end(1)
    # elapsed 0.75 ... 2.5 s and the ETA 2 - 0.25 k s, in whole seconds (tqdm rounds down)
    assert [re.search(r"1/5 steps \[(\d\d:\d\d)<", d).group(1) for d in drawn] == ["00:00"] + ["00:01"] * 4 + ["00:02"] * 3
    assert [re.search(r"<(\d\d:\d\d),", d).group(1) for d in drawn] == ["00:01"] * 4 + ["00:00"] * 4
    # the in-call estimate, labelled, from step 1's rate: 0.25 / 0.5 s done, then at most 99 %
    assert [re.search(r"step 2 ~(\d+) % \(est\.\)", d).group(1) for d in drawn] == ["50"] + ["99"] * 7
    assert not _live_threads()


def test_a_terminal_of_unknown_size_gets_the_default_width():
    assert progress.sized(-1) is None and progress.sized(0) is None and progress.sized(None) is None
    assert progress.sized(100) == 100


def test_the_eta_counts_down_from_the_last_update():
    assert progress.eta_seconds(10.0, 4.0) == 6.0 and progress.eta_seconds(3.0, 5.0) == 0.0


@pytest.mark.parametrize("error", [KeyboardInterrupt, cli.UsageError])
def test_the_bar_is_closed_and_its_thread_stopped_when_the_body_raises(error):
    out = Stream(False)
    with pytest.raises(error):
        with progress.Progress(10, enabled=True, file=out, refresh_s=0.05) as bar:
            bar.update(3)
            assert _live_threads()
            raise error("stop")
    assert not _live_threads() and out.getvalue().endswith("\n") and "3/10" in out.getvalue()
    size = len(out.getvalue())
    time.sleep(0.2)
    bar.update(1)
    assert len(out.getvalue()) == size        # nothing drawn after the close


def test_iterate_counts_each_item_as_its_body_finishes():
    out = Stream(False)
    with progress.Progress(3, unit="margin", enabled=True, file=out) as bar:
        seen = [bar.bar.n for _ in bar.iterate("abc")]
    assert seen == [0, 1, 2] and bar.bar.n == 3


# ----------------------------------------------------------------------------- the sweep

def _sweep(tmp_path, *flags, text=FAST):
    return cli.main_wrapper(sweep.main, [str(write(tmp_path, text)), "--out", str(tmp_path / "out"), *flags])


def test_sweep_with_progress_draws_a_bar_on_a_pipe(tmp_path, capsys):
    assert _sweep(tmp_path, "--progress") == 0
    err = capsys.readouterr().err
    assert "\r" in err and "rollouts/s" in err
    final = [part for part in err.split("\r") if part.startswith("tiny: 100%")]
    assert final and "24/24 rollouts" in final[-1], err
    assert "] tiny pid rollouts" not in err            # the bar, not the line per chunk
    assert "tiny: compiled 1 program(s)" in err         # the one-line messages stay
    assert not _live_threads()


def test_sweep_without_progress_prints_todays_lines(tmp_path, capsys):
    for flags in ((), ("--no-progress",)):
        assert _sweep(tmp_path, *flags, "--fresh") == 0
        err = capsys.readouterr().err
        assert "\r" not in err and "%|" not in err, err
        lines = err.strip().splitlines()
        assert lines[0].startswith("tiny: 24 rollouts in 1 jobs") and "compiled 1 program(s)" in lines[1]
        assert lines[2].startswith("[1/1] tiny pid rollouts 0-23 of 24: ") and "rollouts/s" in lines[2]


def test_sweep_counts_every_call_inside_a_chunk(tmp_path, capsys):
    assert _sweep(tmp_path, "--progress", "--devices", "1", text=TWO_CALLS) == 0
    err = capsys.readouterr().err
    # one chunk of 2048 rows in calls of 256 (the per-device program holds an eighth of the job)
    assert "256/2048 rollouts" in err and "2048/2048 rollouts" in err   # after the first of eight calls
    assert "call 2/8" in err and "call 8/8" in err


def test_an_interrupted_sweep_closes_its_bar(tmp_path, capsys, monkeypatch):
    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_state, "write_chunk", stop)
    assert _sweep(tmp_path, "--progress") == 130
    err = capsys.readouterr().err
    assert "\ntabjax: interrupted; rerun the same command to resume\n" in err   # on a line of its own
    assert "0/24 rollouts" in err and not _live_threads()


def test_the_flag_reaches_the_sweep(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(sweep, "run", lambda *a, **kw: seen.append(kw["bar"]) or {"figures": [], "wall_time_s": 0.0,
                                                                                   "compile_time_s": 0.0,
                                                                                   "rollout_steps_per_s": None})
    for flags, expected in (((), None), (("--progress",), True), (("--no-progress",), False)):
        assert _sweep(tmp_path, *flags) == 0
        assert seen[-1] is expected


# ----------------------------------------------------------------------------- every command's flags

from tabjax.bench import _run as bench_run  # noqa: E402

MAINS = {"sweep": sweep.main, "tune": tune.main, "worst": worst.main, "margins": margins.main, "compare": compare.main,
         "bench": bench_run.main}


@pytest.mark.parametrize("command", list(MAINS))
def test_every_long_command_takes_progress_flags(command, capsys):
    with pytest.raises(SystemExit) as done:
        MAINS[command](["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "--progress" in text and "--no-progress" in text


@pytest.mark.parametrize("module,name,args", [
    (tune, "afsmc", ["--quick"]), (worst, "step", ["--quick"]), (compare, "hardware", ["--quick"]),
])
@pytest.mark.parametrize("flags,expected", [((), None), (("--progress",), True), (("--no-progress",), False)])
def test_the_flag_reaches_each_study(module, name, args, flags, expected, monkeypatch, tmp_path):
    class Seen(Exception):
        pass

    def run(*a, **kw):
        raise Seen(kw.get("bar"))

    monkeypatch.setattr(module, "run", run)
    with pytest.raises(Seen) as seen:
        module.main([name, "--out", str(tmp_path / "out"), *args, *flags])
    assert seen.value.args[0] is expected


@pytest.mark.parametrize("flags,expected", [((), None), (("--progress",), True), (("--no-progress",), False)])
def test_the_flag_reaches_the_margins(flags, expected, monkeypatch, tmp_path):
    class Seen(Exception):
        pass

    def run(plan, **kw):
        raise Seen(kw.get("bar"))

    monkeypatch.setattr(margins, "run", run)
    with pytest.raises(Seen) as seen:
        margins.main(["--quick", "--out", str(tmp_path / "out"), *flags])
    assert seen.value.args[0] is expected
