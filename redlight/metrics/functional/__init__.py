"""Pure metric computations (the functional twins of the torchmetrics classes).

Every reported number is a masked mean of one per-sample column: ADE is the mean of per-sample ADE over
eligible frames of a slice, a rule rate is the mean of a 0/1 event over its eligible frames, and so on.
``*_columns`` functions compute the per-sample columns of one batch; ``summarize`` turns columns and a list
of ``Spec`` into the reported values and counts. The same specs drive the bootstrap.
"""

from redlight.metrics.functional.aux import AUX_SPECS, aux_agreement, aux_columns
from redlight.metrics.functional.comfort import COMFORT_SPECS, comfort, comfort_columns
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.coverage import COVERAGE_SPECS, coverage, coverage_columns
from redlight.metrics.functional.displacement import (
    DISPLACEMENT_SPECS,
    displacement,
    displacement_columns,
    displacement_specs,
)
from redlight.metrics.functional.probe import PROBE_SPECS, counterfactual_probe, probe_columns
from redlight.metrics.functional.rules import RULE_SPECS, rule_columns, rule_compliance
from redlight.metrics.functional.sensitivity import SENSITIVITY_SPECS, plan_sensitivity, sensitivity_columns
from redlight.metrics.functional.summary import Spec, summarize

__all__ = [
    "AUX_SPECS", "COMFORT_SPECS", "COVERAGE_SPECS", "DISPLACEMENT_SPECS", "PROBE_SPECS", "RULE_SPECS",
    "SENSITIVITY_SPECS", "plan_sensitivity", "sensitivity_columns",
    "MetricConfig", "Spec", "aux_agreement", "aux_columns", "comfort", "comfort_columns", "counterfactual_probe",
    "coverage", "coverage_columns", "probe_columns",
    "displacement", "displacement_columns", "displacement_specs", "rule_columns", "rule_compliance", "summarize",
]
