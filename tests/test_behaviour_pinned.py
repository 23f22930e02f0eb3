"""The figures of the seed scenario are pinned: a change of structure must not move them.

Values from `companion replay --scenario paper --method M --seed 1 --json` (600 s at 5 kHz), as
published in the README's per-seed table.  The `ekf` figure moved once, by 2e-5 of itself, when
its linearisation chunks became independent of how the samples are pushed (0.76187 → 0.76186),
and once when J moved from each noisy gyro sample to the window's line through the rates
(docs/design.md §4.6; angle 0.761860 → 0.781071 deg, yaw 0.014956 → 0.280077 deg), and once
when the gyro scale and cross-axis error states came on by default (§4.13; the truth gyro is
ideal here, the filter's priors 1 % and 2 mrad: angle 0.781071 → 0.658300 deg, yaw 0.280077 →
0.250456 deg), and once when the chunks' linearisation was kept up to a 1e-3 rad/s move instead
of 1e-4 (what it leaves out, δᵀSδ, stays below 1e-4 of a window mean's noise; the final bias
moves by ~1e-8 rad/s: angle 0.658300 → 0.657849 deg, yaw 0.250456 → 0.249604 deg).
"""

from __future__ import annotations

import pytest

from companion.replay.scenario import replay_scenario
from companion.sim.run import scenario_config
from companion.sim.scenario import load_scenario

PINNED = {  # method: (final attitude angle deg, final yaw deg)
    "ekf": (0.6578486472020961, 0.24960361374274903),
    "paper": (28.842058109785867, -355.6147599721707),
    "off": (29.325612159728134, -364.818843684737),
}


@pytest.mark.parametrize("method", sorted(PINNED))
def test_paper_scenario_seed_1_is_unchanged(method: str) -> None:
    sc = load_scenario("paper")
    summary = replay_scenario(sc, scenario_config(sc, None, method), 1).summary
    final = summary["attitude_error_deg"]["final"]
    angle, yaw = PINNED[method]
    assert final["angle"] == pytest.approx(angle, rel=1e-6)
    assert final["yaw"] == pytest.approx(yaw, rel=1e-6, abs=1e-9)
