"""GlobalMapNet's GAP in the scene report: a scene's columns and the run's pooled figure.

Both use the report names (docs/metrics.md, "Report names"): `GMN_mGAP`, `GMN_GAP_<class>`,
`n_gt_<class>` with the short class suffixes of every other column; never `GAP_<class>` alone.
"""

from __future__ import annotations

from typing import Any

from histrackmap.metrics.config import SHORT_CLASS
from histrackmap.metrics.gap import GapRecords, summarise
from histrackmap.types import MapClass


def gmn_columns(per_class: list[GapRecords]) -> dict[str, float | None]:
    """GMN_mGAP and GMN_GAP_<class> of one scene (fractions; None where the class has no GT)."""
    summary = summarise(per_class)
    row: dict[str, float | None] = {"GMN_mGAP": summary["mGAP"]}
    for c in MapClass:
        row[f"GMN_GAP_{SHORT_CLASS[int(c)]}"] = summary[f"GAP_{c.label}"]
    return row


def pooled_gmn(scenes: list[list[GapRecords]]) -> dict[str, Any]:
    """GAP pooled over the scenes (their records sorted together, as GlobalMapNet pools its maps):
    {"GMN_mGAP", "GMN_GAP_<class>", "n_gt_<class>", "n_pred_<class>", "AP_at_<class>": {"<threshold>": AP}}."""
    summary = summarise([GapRecords.pool([scene[c] for scene in scenes]) for c in range(len(MapClass))])
    out: dict[str, Any] = {"GMN_mGAP": summary["mGAP"]}
    for c in MapClass:
        short = SHORT_CLASS[int(c)]
        out[f"GMN_GAP_{short}"] = summary[f"GAP_{c.label}"]
        for key in ("n_gt", "n_pred", "AP_at"):
            out[f"{key}_{short}"] = summary[f"{key}_{c.label}"]
    return out
