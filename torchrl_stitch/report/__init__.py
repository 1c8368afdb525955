"""The paper's three tables, from the metrics the experiment's stages wrote.

:func:`build_results` (:mod:`.results`) reads the ``metrics.json`` of the stages that
:mod:`~torchrl_stitch.stage_names` names into ``results.json``'s structure, and
:func:`render_report` (:mod:`.tables`) writes ``REPORT.md``'s tables.
"""

from .results import build_results, paired_to_no_shift
from .tables import (
    DRIVING_HEADERS,
    alignment_table,
    driving_table,
    efficiency_table,
    render_report,
    unpaired_table,
)

__all__ = [
    "DRIVING_HEADERS",
    "alignment_table",
    "build_results",
    "driving_table",
    "efficiency_table",
    "paired_to_no_shift",
    "render_report",
    "unpaired_table",
]
