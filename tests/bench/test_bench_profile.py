"""tabjax bench --profile: the trace summary against a trace written by hand, and the command's
records against their own definitions."""
import json
import math

import pytest

from tabjax.bench import _profile as profile
from cli_helpers import run_command



def _event(name, ts, dur, tid):
    return {"ph": "X", "name": name, "ts": ts, "dur": dur, "pid": 1, "tid": tid}


def test_the_summary_of_a_trace_written_by_hand():
    steps, events = 2, []
    for tid in (10, 11):   # two devices, two steps each: fusion.1 (3 us + a 1 us tail), copy.4 (2 us), 1 us gaps
        t = 0.0
        for _ in range(steps):
            events += [_event("add_select_fusion.1", t, 3.0, tid), _event("end: add_select_fusion.1", t + 3.0, 1.0, tid),
                       _event("copy.4", t + 5.0, 2.0, tid)]
            t += 8.0
    events += [_event("ThunkExecutor::Execute", 0.0, 100.0, 10), _event("$api.py:1 block_until_ready", 0.0, 90.0, 10),
               _event("copy.9", 0.0, 50.0, 99)]   # a host thread: fewer kernels, not one of the two devices
    got = profile.summarize(events, steps, threads=2, names={"add_select_fusion.1": "jit(_where)/select_n"})
    # per thread: span 0..15 us, 12 us in kernels; 2 kernels per step (the tail is not one)
    assert got["threads"] == 2 and got["kernels_per_step"] == 2.0
    assert math.isclose(got["us_per_step"], 15.0 / 2) and math.isclose(got["in_kernels_share"], 12.0 / 15.0)
    assert math.isclose(got["us_per_kernel"], 24.0 / 8)
    fusion, copy = got["by_kind"]
    assert fusion == {"kind": "add_select_fusion", "share": 8 / 12, "us_per_step": 4.0, "per_step": 1.0,
                      "operation": "jit(_where)/select_n"}
    assert copy["kind"] == "copy" and math.isclose(copy["share"], 4 / 12) and copy["operation"] is None
    assert profile.summarize([], 1, 1) == {"unavailable": "the trace holds no kernel events"}


def test_overlapping_kernel_events_on_a_thread_count_once_in_the_busy_time():
    # a kernel event inside another (and one overlapping its end) on the same thread: the thread
    # is busy 12 us (0..10, 12..14) of its 14 us span, never more than its span
    events = [_event("fusion.1", 0.0, 8.0, 1), _event("fusion.2", 2.0, 3.0, 1), _event("copy.3", 6.0, 4.0, 1),
              _event("copy.4", 12.0, 2.0, 1)]
    got = profile.summarize(events, 1, threads=1)
    assert math.isclose(got["in_kernels_share"], 12.0 / 14.0) and got["kernels_per_step"] == 4.0
    # by kind, each microsecond once: fusion 0..8, copy 8..10 and 12..14
    shares = {r["kind"]: r["share"] for r in got["by_kind"]}
    assert math.isclose(shares["fusion"], 8 / 12) and math.isclose(shares["copy"], 4 / 12)
    # a kernel's "end:" tail nested inside its event (as XLA's CPU runtime records it) adds nothing
    nested = [_event("fusion.1", 0.0, 4.0, 1), _event("end: fusion.1", 3.0, 1.0, 1), _event("copy.2", 5.0, 1.0, 1)]
    got = profile.summarize(nested, 1, threads=1)
    assert math.isclose(got["in_kernels_share"], 5.0 / 6.0) and got["kernels_per_step"] == 2.0
    assert math.isclose(sum(r["share"] for r in got["by_kind"]), 1.0)


def test_op_names_come_from_the_hlo_metadata():
    text = ('  %add_select_fusion.25 = f32[2048]{0} fusion(%a, %b), kind=kLoop, calls=%fused_computation.44, '
            'metadata={op_name="jit(local)/shard_map/vmap(jit(rollout))/while/body/closed_call/jit(_where)/select_n" '
            'stack_frame_id=651}\n  %copy.3 = f32[8]{0} copy(%x)\n')
    assert profile.op_names(text) == {"add_select_fusion.25": "closed_call/jit(_where)/select_n"}
    assert profile.kernel_kind("pad_reduce_fusion.18") == "pad_reduce_fusion" and profile.kernel_kind("copy") == "copy"


@pytest.mark.slow
def test_the_quick_profile_writes_consistent_records(tmp_path):
    proc = run_command("bench", "--profile", "--quick", "--out", tmp_path)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "profile.json").read_text())
    assert not (tmp_path / "bench.json").exists()
    trace, per = data["trace"], data["per_rollout_step"]
    assert "unavailable" not in trace, trace
    # the AFSMC's step at 2048 rows per device is dozens of kernels (the loop is not one call)
    assert data["rows_per_device"] * data["devices"] == data["batch"] and trace["kernels_per_step"] > 20
    assert math.isclose(sum(r["share"] for r in trace["by_kind"]), 1.0, rel_tol=1e-9)
    assert 0.0 < trace["in_kernels_share"] <= 1.0   # (how much, a timing, is not tested: another process shares the cores)
    # the rates are the cost analysis's counts times the measured rate
    assert math.isclose(data["achieved_gflops"], per["flops"] * data["rollout_steps_per_s"] / 1e9, rel_tol=1e-12)
    assert math.isclose(data["flops_per_byte"], per["flops"] / per["bytes"], rel_tol=1e-12)
    assert 100 < per["flops"] < 10_000   # a few hundred flops per AFSMC rollout-step
    assert "kernels" in (tmp_path / "profile.md").read_text()
