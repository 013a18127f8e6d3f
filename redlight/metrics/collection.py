"""One MetricCollection per stage, cloned from one template with the stage prefix."""

from __future__ import annotations

from torchmetrics import MetricCollection

from redlight.metrics.aux import AuxAgreementMetrics
from redlight.metrics.comfort import ComfortMetrics
from redlight.metrics.coverage import CoverageMetrics
from redlight.metrics.displacement import DisplacementMetrics
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.probe import CounterfactualProbe
from redlight.metrics.rules import RuleComplianceMetrics
from redlight.metrics.sensitivity import PlanSensitivity


def metric_template(cfg: MetricConfig | None = None, coverage: bool = True) -> MetricCollection:
    """All metrics, unprefixed. Keys come out as the metrics' own keys (``tl/ade@3s``, ...)."""
    cfg = cfg or MetricConfig()
    metrics = {
        "displacement": DisplacementMetrics(cfg),
        "rules": RuleComplianceMetrics(cfg),
        "aux": AuxAgreementMetrics(cfg),
        "comfort": ComfortMetrics(cfg),
        "probe": CounterfactualProbe(cfg),
        "sensitivity": PlanSensitivity(cfg),
    }
    if coverage:
        metrics["coverage"] = CoverageMetrics(cfg)
    return MetricCollection(metrics, compute_groups=False)


def stage_collections(cfg: MetricConfig | None = None, stages=("val", "test")) -> dict[str, MetricCollection]:
    """``{'val': collection prefixed 'val/', 'test': ...}`` cloned from one template."""
    template = metric_template(cfg)
    return {stage: template.clone(prefix=f"{stage}/") for stage in stages}
