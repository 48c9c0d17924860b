"""The safety drills' short variants (benchmarks/drill_*.py; the long ones: benchmarks/drills.py).

Both run on the in-process path (simulated time, or a fake clock), so their figures are the
pipeline's and not the machine's: they may be asserted.
"""

from __future__ import annotations

from tests.helpers import load_benchmark


def test_drill_a_every_contact_loss_stops_the_arm_and_nothing_moves_meanwhile() -> None:
    drill = load_benchmark("drill_contact_loss")
    result = drill.run(long=False)
    assert result["losses"] == drill.SHORT and result["failed"] == 0, result
    assert result["motion_while_lost"] == 0
    # Simulated time: the settings' bound, plus one frame period per frame the link drops.
    frame_ms = 1e3 / 15.0
    assert result["loss_to_zero_twist_ms"]["worst"] <= result["no_drop_bound_ms"] + 2 * frame_ms, result


def test_drill_c_fuzzing_crashes_nothing_and_moves_nothing() -> None:
    drill = load_benchmark("drill_fuzz")
    result = drill.run(long=False)
    assert result["messages"] == drill.SHORT * len(drill.KEYS)
    assert result["crashes"] == 0, result["crash_examples"]
    assert result["twists_caused"] == 0 and result["arm_still"] and not result["bridge_moving"]
    assert result["estimates_published"] == 0
    for key, outcomes in result["outcomes"].items():
        # Every kind of bad payload was tried on every key, and each was refused for its reason.
        for reason in ("invalid", "oversize", "sender", "epoch", "sequence", "future_stamp"):
            assert outcomes.get(reason, 0) > 0, (key, outcomes)
