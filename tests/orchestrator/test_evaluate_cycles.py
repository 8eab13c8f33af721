"""`evaluate_scenarios`: full cycles through an in-process daemon on the simulated cell."""

from __future__ import annotations

from clutterscope.orchestrator.cycle import _stages
from clutterscope.orchestrator.cycle._stages import StageError
from clutterscope.orchestrator.daemon import evaluate_scenarios


async def test_a_failed_cycle_is_reported_and_the_evaluation_goes_on(tmp_path, monkeypatch):
    prepared: list[str] = []

    async def failing_prepare(ctx: _stages.CycleContext) -> dict:
        prepared.append(ctx.run.run_id)
        raise StageError("the lamp caught fire (injected)")

    monkeypatch.setitem(_stages.STAGE_FUNCTIONS, "prepare", failing_prepare)
    outcomes = await evaluate_scenarios(
        ["lemons-bags"], [0, 1], runs=tmp_path, settings={"detector": "rx"}
    )
    # The first cycle's fault leaves the daemon FAULTED; without a reset the second cycle
    # could not start, and the evaluation would end with an error instead of this table.
    assert [(o.seed, o.status) for o in outcomes] == [(0, "failed"), (1, "failed")]
    assert len(prepared) == 2
    assert all("injected" in (o.cause or "") for o in outcomes)
    assert all(o.auc_roc is None and o.exposure_change_pct is None for o in outcomes)
