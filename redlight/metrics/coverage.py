"""The kinematic coverage diagnostic as a torchmetrics Metric (ignores predictions)."""

from redlight.metrics.base import ColumnMetric
from redlight.metrics.functional.coverage import COVERAGE_SPECS, coverage_columns


class CoverageMetrics(ColumnMetric):
    """Keys ``coverage/{all,tl_relevant,tl_not_relevant}/{trigger | red_light | near_stop_line}``."""

    higher_is_better = None

    def specs(self, cfg):
        return COVERAGE_SPECS

    def columns(self, preds, batch, cfg):
        return coverage_columns(batch, cfg)
