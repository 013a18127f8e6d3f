"""The counterfactual rule probe as a torchmetrics Metric."""

from redlight.metrics.base import ColumnMetric
from redlight.metrics.functional.probe import PROBE_SPECS, probe_columns


class CounterfactualProbe(ColumnMetric):
    """Keys ``probe/travel_delta@5s``, ``probe/red_overshoot/{original,swapped}``, ``probe/decision_flip``,
    ``probe/aux_color_flip`` and ``probe/aux_p_red/{red,red_swapped,green,green_swapped}`` (each with ``/n``);
    n = 0 on data without swapped frames."""

    higher_is_better = None

    def specs(self, cfg):
        return PROBE_SPECS

    def columns(self, preds, batch, cfg):
        return probe_columns(preds, batch, cfg)
