"""The run metrics are defined once (mmctl.runs.metrics) and everything else derives from them."""


from __future__ import annotations

from mmctl.runs.metrics import RUN_METRICS
from mmctl.study import compare as compare
from mmctl.study.table import METRICS


def test_one_list_of_metrics():
    names = [m.name for m in RUN_METRICS]
    assert len(set(names)) == len(names)
    assert list(METRICS[: len(names)]) == names
    table = [k for k, _, _ in compare.COLUMNS]
    assert [n for n in table if n in names] == [m.name for m in RUN_METRICS if m.label]
