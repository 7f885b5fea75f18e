"""keto bench: the step counts behind the physics-step floor (figures themselves are printed, not
asserted: speed is measured by benchmarks, never by timed tests)."""

from __future__ import annotations

from keto.sim.pybullet import Sim
from keto.timing import episode_benchmark


def test_steps_are_counted_per_setting_and_cleared_by_reset():
    sim = Sim()
    try:
        sim.step(5)
        sim.configure(1 / 240, 200)
        sim.step(3)
        assert dict(sim.step_counts) == {(1 / 240, 50): 5, (1 / 240, 200): 3}
        sim.bare_steps(dict(sim.step_counts))  # the floor's own steps are not the episode's
        assert sum(sim.step_counts.values()) == 8 and (sim.timestep, sim.solver_iterations) == (1 / 240, 200)
        sim.reset()
        assert dict(sim.step_counts) == {}
    finally:
        sim.close()


def test_bench_reports_the_floor_of_the_episodes_own_steps():
    result = episode_benchmark("hammer", "oracle", "test/hammer", 1)
    # an episode steps about a thousand times (settling, grasp, carry, stroke, retreat)
    assert result["steps"] > 300 and result["floor_seconds"] > 0
    assert result["wall_over_floor"] == result["mean_seconds"] / result["floor_seconds"]
    assert any(line.strip().startswith("physics-step floor:") for line in result["lines"])
