"""Aux-head agreement as a torchmetrics Metric."""

from redlight.metrics.base import ColumnMetric
from redlight.metrics.functional.aux import AUX_SPECS, aux_columns


class AuxAgreementMetrics(ColumnMetric):
    """Keys ``aux/tl_presence_acc``, ``aux/tl_color_acc``, ``aux/sl_presence_acc``, ``aux/sl_rho_mae`` (m),
    ``aux/sl_orient_mae_deg``. Accuracies are higher-is-better, errors lower; absent heads give NaN, n = 0."""

    higher_is_better = None

    def specs(self, cfg):
        return AUX_SPECS

    def columns(self, preds, batch, cfg):
        return aux_columns(preds, batch, cfg)
