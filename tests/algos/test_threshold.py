"""algos.bench.race: the race to a success threshold, on models whose learning curve is known."""

from __future__ import annotations

import types

import pytest

import algos.bench.race as threshold
from algos.bench.race import Contender, race, summarise, table


class Curve:
    """A model whose success after n env steps is ``curve(n)``; learn(k) trains k more."""

    def __init__(self, curve, log: list[str], name: str, sb3: bool = False) -> None:
        self.curve, self.log, self.name, self.sb3 = curve, log, name, sb3
        self.num_timesteps = 0
        self.resets: list[bool] = []

    def learn(self, steps: int, reset_num_timesteps: bool | None = None) -> None:
        self.log.append(self.name)
        if self.sb3:
            self.resets.append(bool(reset_num_timesteps))
        self.num_timesteps += steps


@pytest.fixture
def scored(monkeypatch):
    """evaluate() reads the model's own curve (no env, no policy)."""

    def evaluate(model, goals):
        return types.SimpleNamespace(success_rate=model.curve(model.num_timesteps))

    monkeypatch.setattr(threshold, "evaluate", evaluate)


def test_each_contender_stops_at_its_first_evaluation_past_the_threshold(scored):
    log: list[str] = []
    models: dict[str, list[Curve]] = {"fast": [], "slow": []}

    def build(name, curve, sb3=False):
        def make(seed):
            model = Curve(curve, log, name, sb3)
            models[name].append(model)
            return model

        return make

    fast = Contender("fast", build("fast", lambda n: n / 4000), warmup_steps=100)
    slow_curve = build("slow", lambda n: n / 10_000, sb3=True)
    slow = Contender("slow", slow_curve, sb3_api=True, warmup_steps=100)
    results = race([fast, slow], seeds=[0, 1], threshold=0.5, chunk=1000, max_steps=4000)
    by = {(r.name, r.seed): r for r in results}
    assert by["fast", 0].steps == 2000 and by["fast", 0].success == [0.25, 0.5]
    assert by["slow", 0].steps is None and by["slow", 0].trained == 4000  # 0.4 at the cap
    # warm-ups first (one throwaway model each), then the chunks interleaved, seed by seed
    assert log[:2] == ["fast", "slow"]
    assert log[2:8] == ["fast", "slow", "fast", "slow", "slow", "slow"]
    assert models["slow"][1].resets == [True, False, False, False]  # SB3 counts on
    rows = summarise(results)
    assert [(r.name, r.reached, r.median_steps) for r in rows] == [("fast", 2, 2000),
                                                                   ("slow", 0, None)]  # fmt: skip
    text = table(rows, 0.5, 4000)
    assert "| fast | 2/2 | 2,000 |" in text and "| slow | 0/2 | not by 4,000 | - |" in text
    assert all(r.seconds >= 0 for r in results)


def test_bad_race_settings_are_refused():
    with pytest.raises(ValueError, match=r"threshold=88: must be a fraction"):
        race([], [0], threshold=88, chunk=10, max_steps=100)
    with pytest.raises(ValueError, match="chunk=200, max_steps=100"):
        race([], [0], threshold=0.88, chunk=200, max_steps=100)
