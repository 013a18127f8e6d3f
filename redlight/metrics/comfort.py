"""Comfort (jerk RMS, max deceleration) as a torchmetrics Metric."""

from redlight.metrics.base import ColumnMetric
from redlight.metrics.functional.comfort import COMFORT_SPECS, comfort_columns


class ComfortMetrics(ColumnMetric):
    """Keys ``comfort/{tl,nontl}/{pred,gt}_{jerk_rms,max_decel}``."""

    higher_is_better = None

    def specs(self, cfg):
        return COMFORT_SPECS

    def columns(self, preds, batch, cfg):
        return comfort_columns(preds["future_delta"], batch, cfg)
