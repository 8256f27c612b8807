"""`gatewayd budget`: the AN5551 error budget (sections 4 and 6) for a part and a configuration.

The computation is in `gatewayd.budget.model` (`compute_budget`), the table in
`gatewayd.budget.report`; the command (``gatewayd budget``) is `gatewayd.budget.cli`, which sits above
the config loader (it reads a gateway config's chip, ODR and full scale) as this package cannot.
"""

from __future__ import annotations

from gatewayd.budget.model import (
    CALIBRATIONS,
    FORMULAS,
    ROW_KEYS,
    VRE_CONDITION_G_RMS,
    Budget,
    BudgetSettings,
    Row,
    compute_budget,
)
from gatewayd.budget.report import render_text
from gatewayd.calibration.runtime2d import DEFAULT_ACCURACY_DEG

__all__ = ["CALIBRATIONS", "DEFAULT_ACCURACY_DEG", "FORMULAS", "ROW_KEYS", "VRE_CONDITION_G_RMS", "Budget",
           "BudgetSettings", "Row", "compute_budget", "render_text"]
