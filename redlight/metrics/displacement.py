"""ADE/FDE on the TL and non-TL slices and scenario-bucketed ADE, as a torchmetrics Metric."""

from redlight.metrics.base import ColumnMetric
from redlight.metrics.functional.displacement import displacement_columns, displacement_specs


class DisplacementMetrics(ColumnMetric):
    """Keys ``tl/ade@3s``, ``nontl/fde@3s``, ``bucket/tl/future_decel/ade@5s``, ``path/curve_gain@3s`` ... (each
    with ``/n``).

    ``update(preds, batch)`` reads ``preds['future_delta']`` (B, 50, 2) metres.
    """

    higher_is_better = False

    def specs(self, cfg):
        return displacement_specs(cfg)

    def columns(self, preds, batch, cfg):
        return displacement_columns(preds["future_delta"], batch, cfg)
