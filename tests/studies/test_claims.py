"""The paper's claims that reproduce under the documented conventions (docs/model.md) are asserted; claims.md states the
others with numbers."""
import pytest

from tabjax.report import claims

# every test here reads the paper's full run (the session's paper_results: 20 s to compute)
pytestmark = pytest.mark.slow


def test_claims_1_2_5_reproduce(paper_results):
    metrics, _, trajectories = paper_results
    verdicts = {c.number: c for c in claims.evaluate(metrics, trajectories)}
    for number in (1, 2, 5):
        assert verdicts[number].verdict == "reproduced", verdicts[number]


def test_partial_claims_are_reported_with_numbers(paper_results):
    metrics, _, trajectories = paper_results
    judged = claims.evaluate(metrics, trajectories)
    text = claims.to_markdown(judged)
    by_number = {c.number: c for c in judged}
    # Claim 3: the PID settles faster than the proposed controller on all three references
    assert by_number[3].verdict == "partly reproduced"
    for exp in ("tracking_step", "tracking_sine", "tracking_triangle"):
        assert metrics[exp]["pid"]["settling_time_s"] < metrics[exp]["afsmc"]["settling_time_s"]
        assert f"{exp}/pid: settling" in text
    # Claim 4: LQR is much slower and the proposed controller has no steady-state error, but the
    # PID/SMPI do not oscillate at the eq. 37 switches (the friction is continuous there)
    assert by_number[4].verdict == "partly reproduced"
    assert metrics["varying_friction"]["lqr"]["settling_time_s"] > 2 * metrics["varying_friction"]["afsmc"]["settling_time_s"]
    assert "sign changes within 2 s of 6.28/12.56 s" in text


def test_sign_changes_counts_crossings_outside_the_dead_band():
    assert claims.sign_changes([1.0, 0.5, -0.5, 0.005, -0.005, 0.2]) == 2
    assert claims.sign_changes([3.0, 2.0, 1.0, 0.001]) == 0
