"""Path learning (control.ilc): what a pass teaches, where it is applied, when it is
forgotten, and that it does learn a repeating error - on its own and in the loop."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from control.commands import StartRun
from control.ilc import PathLearner, PathLearningConfig
from control.recipes import PAPER_STAGES
from control.sequencer import Phase
from control.simulate import SimulateOptions, build_loop

DT = 0.03
N = 3000  # samples per pass (one pass = progress 0 -> 1)


def _bump(p: np.ndarray | float, at: float = 0.5, width: float = 0.02) -> np.ndarray:
    return 0.3 * np.exp(-(((np.asarray(p) - at) / width) ** 2))


def _pass(learner: PathLearner, cycle: int, error_of: object) -> np.ndarray:
    """One pass at constant feed; ``error_of(p, u_ff)`` gives the error met. Returns errors."""
    learner.start_feeding(("run", 0), cycle)
    errs = []
    for k in range(N):
        p = k / (N - 1)
        e = error_of(p, learner.feedforward(p))  # type: ignore[operator]
        learner.observe(p, e)
        errs.append(e)
    return np.array(errs)


def test_nothing_is_pushed_before_a_pass_was_learned() -> None:
    learner = PathLearner(period_s=DT)
    _pass(learner, 0, lambda p, u: float(_bump(p)))
    assert learner.passes == 0
    assert learner.feedforward(0.5) == 0.0


def test_a_pass_teaches_a_push_where_the_error_was_met_minus_the_lead() -> None:
    cfg = PathLearningConfig(gain=0.8, lead_s=0.12, smooth_bins=4.0)
    learner = PathLearner(cfg, period_s=DT)
    _pass(learner, 0, lambda p, u: float(_bump(p)))
    learner.start_feeding(("run", 0), 1)  # the next cycle of the same stage folds it in
    assert learner.passes == 1
    grid = np.linspace(0.0, 1.0, 20001)
    ff = np.array([learner.feedforward(p) for p in grid])
    # Too little force met around the middle -> push more there, ~γ·0.3 N at the peak...
    assert 0.8 * 0.3 * 0.85 <= ff.max() <= 0.8 * 0.3 * 1.02
    # ...placed 4 samples (0.12 s) earlier on the path, where the command had to act.
    lag = 4 / (N - 1)
    assert grid[np.argmax(ff)] == pytest.approx(0.5 - lag, abs=0.3 / cfg.bins + 1e-4)
    # A constant offset is the integral's business: the table has zero mean.
    assert abs(learner.table.mean()) < 1e-9
    assert abs(learner.feedforward(0.1)) < 0.01


def test_a_repeating_error_is_learned_away_pass_by_pass() -> None:
    """A toy cell whose force error is a repeating disturbance minus the push it got 0.12 s
    (4 cycles) earlier: learning with the matching lead removes it within a few passes."""
    learner = PathLearner(PathLearningConfig(gain=0.8, lead_s=0.12), period_s=DT)
    disturbance = lambda p: float(_bump(p, 0.3) - _bump(p, 0.7, 0.05) + 0.1 * math.sin(9 * p))  # noqa: E731
    history: list[float] = [0.0] * 4
    rms = []
    for cycle in range(6):
        history[:] = [0.0] * 4

        def error_of(p: float, u: float) -> float:
            history.append(u)
            return disturbance(p) - history.pop(0)

        e = _pass(learner, cycle, error_of)
        rms.append(float(np.sqrt(np.mean((e - e.mean()) ** 2))))
    assert rms[1] < 0.5 * rms[0]
    assert rms[5] < 0.1 * rms[0]


def test_the_push_is_bounded_and_one_sample_teaches_at_most_the_clip() -> None:
    cfg = PathLearningConfig(gain=2.0, limit_n=0.4, error_clip_n=0.5)
    learner = PathLearner(cfg, period_s=DT)
    for cycle in range(5):
        _pass(learner, cycle, lambda p, u: 50.0 if p > 0.5 else -50.0)
    learner.start_feeding(("run", 0), 5)
    assert np.max(np.abs(learner.table)) == pytest.approx(0.4)


def test_a_new_stage_forgets_and_a_resume_in_the_same_cycle_keeps_the_pass() -> None:
    learner = PathLearner(period_s=DT)
    _pass(learner, 0, lambda p, u: float(_bump(p)))
    learner.start_feeding(("run", 0), 0)  # resumed after a hold: same pass, no fold
    assert learner.passes == 0
    learner.start_feeding(("run", 0), 1)
    assert learner.passes == 1 and learner.feedforward(0.5) > 0.1
    learner.start_feeding(("run", 1), 0)  # next stage: another path, force, feed
    assert learner.passes == 0 and not learner.table.any()
    assert learner.feedforward(0.5) == 0.0


def test_non_finite_errors_are_not_learned() -> None:
    learner = PathLearner(period_s=DT)
    _pass(learner, 0, lambda p, u: math.nan)
    learner.start_feeding(("run", 0), 1)
    assert learner.passes == 0 and not learner.table.any()


@pytest.mark.parametrize(("field", "value"), [("gain", -0.1), ("gain", 2.5), ("lead_s", math.nan),
                                              ("smooth_bins", -1.0), ("limit_n", math.inf),
                                              ("bins", 8), ("bins", 100.5)])
def test_bad_settings_are_refused_with_the_field_named(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        PathLearningConfig(**{field: value})


def test_in_the_loop_it_learns_in_one_pass_and_pushes_only_while_feeding_the_next() -> None:
    """Stage 1 with two cycles on the simulator: nothing learned is pushed in the first pass;
    in the second the learned push is in the command while the robot feeds and nowhere else;
    the loop refuses a path-learning setting of the wrong type."""
    loop = build_loop(SimulateOptions(seed=5, tool_mass_kg=1.0))
    rows: list[tuple[int, bool, float, int]] = []

    def on_cycle(lp) -> None:  # type: ignore[no-untyped-def]
        feeding = lp._feeding and lp.sequencer.phase is Phase.FEEDING
        push = lp.path_learner.feedforward(lp._pose().progress) if feeding else 0.0
        rows.append((lp.sequencer.cycle_idx, feeding, push, lp.path_learner.passes))

    loop.on_cycle = on_cycle
    loop.submit(StartRun(1, (replace(PAPER_STAGES[0], cycles=2),)))
    loop.run_for(until=lambda lp: lp.sequencer.cycle_idx == 1 and lp._feeding
                 and lp.sequencer.phase is Phase.FEEDING and lp._pose().progress > 0.3,
                 max_cycles=40000)
    a = np.array(rows)
    first, second = a[a[:, 0] == 0], a[(a[:, 0] == 1) & (a[:, 1] == 1)]
    assert first[:, 1].any() and np.all(first[:, 2] == 0.0) and np.all(first[:, 3] == 0)
    assert len(second) > 1000 and np.all(second[:, 3] == 1)
    assert np.max(np.abs(second[:, 2])) > 0.05  # seed 5's path error teaches ~0.1-0.3 N
    with pytest.raises(ValueError, match="path_learning"):
        loop._set_config({"path_learning": {"gain": 1.0}})
