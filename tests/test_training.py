"""The training engine (kinofleet.training): schedules by hand, and fit's seeding, evaluation
points, early stopping, progress and gradient transform on a tiny linear model."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from kinofleet.training import Evaluation, FitSettings, Task, cosine_schedule, fit, warmup_schedule


def test_cosine_schedule_starts_at_lr_and_decays_on_a_half_cosine():
    lr = cosine_schedule(0.1, 100)
    assert lr(1) == 0.1  # the first step at the full rate
    assert lr(51) == pytest.approx(0.05)  # half-way: cos(pi/2) = 0
    assert lr(100) == pytest.approx(0.05 * (1 + math.cos(math.pi * 99 / 100)))


def test_warmup_schedule_ramps_then_decays_or_stays():
    lr = warmup_schedule(2.0, 120, 20, "cosine")
    assert lr(1) == pytest.approx(2.0 / 20) and lr(20) == pytest.approx(2.0)
    assert lr(70) == pytest.approx(1.0) and lr(120) == pytest.approx(0.0, abs=1e-12)
    assert warmup_schedule(2.0, 120, 20, "constant")(70) == 2.0
    assert warmup_schedule(2.0, 120, 0, "cosine")(60) == pytest.approx(1.0)


def _linear_task(scores=None, *, transform=None, record=None):
    """y = 3x regression; ``scores`` (step -> score) scripts the evaluations."""

    def build(gen: torch.Generator) -> Task:
        model = nn.Linear(1, 1)
        opt = torch.optim.SGD(model.parameters(), lr=0.1)

        def loss() -> torch.Tensor:
            x = torch.randn(8, 1, generator=gen)
            return (model(x) - 3 * x).pow(2).mean()

        def evaluate(step: int, losses: list[float]) -> Evaluation:
            if record is not None:
                record[step] = {k: v.clone() for k, v in model.state_dict().items()}
            point = {"step": step, "n": len(losses)}
            return Evaluation(point, None if scores is None else scores[step])

        return Task(model, opt, evaluate, loss=loss, transform=transform)

    return build


def test_fit_is_seeded_evaluates_on_schedule_and_leaves_the_global_rng_alone():
    settings = FitSettings(steps=25, eval_every=10, seed=1, batch_seed=2)
    torch.manual_seed(123)
    calls: list[int] = []
    a = fit(_linear_task(), settings, progress=calls.append)
    after = torch.rand(1)
    torch.manual_seed(123)
    b = fit(_linear_task(), settings)
    assert torch.equal(torch.rand(1), after)  # the caller's RNG is untouched
    assert all(torch.equal(p, q) for p, q in zip(a.module.parameters(), b.module.parameters()))
    assert [p["step"] for p in a.curve] == [10, 20, 25] and [p["n"] for p in a.curve] == [10, 10, 5]
    assert calls == [10, 10, 5] and a.steps_run == 25 and not a.kept
    assert abs(float(a.module.weight.detach()) - 3.0) < 0.1  # it did learn y = 3x
    c = fit(_linear_task(), FitSettings(steps=25, eval_every=10, seed=1, batch_seed=3))
    assert not torch.equal(c.module.weight, a.module.weight)  # another batch stream, other numbers


def test_early_stopping_restores_the_best_weights():
    scores = {0: 5.0, 2: 4.0, 4: 1.0, 6: 2.0, 8: 3.0, 10: 0.5}
    seen: dict = {}
    out = fit(
        _linear_task(scores, record=seen),
        FitSettings(steps=10, eval_every=2, seed=0, batch_seed=0, evaluate_start=True, patience=2),
    )
    assert out.steps_run == 8 and [p["step"] for p in out.curve] == [0, 2, 4, 6, 8]
    assert out.kept and out.best.step == 4 and out.best.value == 1.0
    assert all(torch.equal(v, seen[4][k]) for k, v in out.module.state_dict().items())


@pytest.mark.parametrize("start", [1.0, math.nan])
def test_a_baseline_start_is_returned_when_nothing_beats_it(start):
    seen: dict = {}
    settings = FitSettings(steps=10, eval_every=5, seed=0, batch_seed=0, evaluate_start=True, start_is_baseline=True)
    out = fit(_linear_task({0: start, 5: 2.0, 10: 3.0}, record=seen), settings)
    assert out.kept and out.best.step == 0  # kept even when its score is not finite
    assert all(torch.equal(v, seen[0][k]) for k, v in out.module.state_dict().items())
    plain = fit(_linear_task({0: 1.0, 5: 2.0, 10: 3.0}), FitSettings(10, 5, 0, 0, evaluate_start=True))
    assert plain.best.step == 0 and plain.kept  # a finite start also wins without being the baseline


def test_the_gradient_transform_acts_before_each_step():
    seen: dict = {}
    out = fit(_linear_task(transform=lambda g: g.zero_(), record=seen), FitSettings(5, 5, 0, 0, evaluate_start=True))
    assert all(torch.equal(v, seen[0][k]) for k, v in out.module.state_dict().items())  # no step moved it


def test_a_task_gives_exactly_one_of_loss_and_gradient():
    def build(gen):
        model = nn.Linear(1, 1)
        return Task(model, torch.optim.SGD(model.parameters(), lr=0.1), lambda s, losses: Evaluation({}))

    with pytest.raises(ValueError, match="exactly one"):
        fit(build, FitSettings(steps=1, eval_every=1, seed=0, batch_seed=0))
