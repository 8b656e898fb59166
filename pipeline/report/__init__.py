"""The data-quality report of a build (DESIGN.md §2.6) and the QC hook of `mfm build`.

:func:`apply_quality_flags` computes :func:`stages.qc.quality.quality_signals` for each
registered scan and writes ``attrs['quality']`` and ``attrs['flags']`` of
``scans/<id>``. :func:`write_report` gathers one row per scan (status, reasons,
QC signals, the model's χ² outlier p-value, seconds per stage), validates the table
against :data:`SCHEMA`, and writes the HTML page (self-contained: PNGs embedded
as base64, a paginated, sortable and filterable table, no network) and the table as CSV and Parquet beside it
(by default beside the store: :func:`default_report_path`).

Modules (private; every public name is importable from ``pipeline.report``):
``_schema`` (:data:`SCHEMA`, :func:`validate_table`), ``_qc`` (the QC step: thresholds,
:func:`scan_quality`, :func:`quality_task` (a build's per-scan task on the cluster),
:func:`apply_quality_flags` (the driver's pass: what the tasks did not compute)), ``_table`` (:func:`scan_rows`),
``_figures`` (the PNGs), ``_html`` (:func:`write_report`, where it goes), ``_colour``
(the colour columns and flags: :func:`colour_table`; :func:`apply_colour_quality`, the
build's step after the colour model that stores each scan's colour signals).
"""
from ._colour import apply_colour_quality, colour_table
from ._figures import (draw_mesh, fig_failures, fig_histograms, fig_landmarks, fig_missing,
                       fig_model, fig_thumbnail)
from ._html import (MAX_THUMBNAILS, REPORT_VERSION, default_report_path, report_fingerprint,
                    report_outputs, report_path, write_report)
from ._qc import (DEFAULT_OUTLIER_P, QC_VERSION, apply_quality_flags, outlier_threshold,
                  quality_fingerprint, quality_task, scan_quality, thresholds)
from ._schema import SCHEMA, STAGES, STATUSES, SchemaError, validate_table
from ._table import scan_rows

__all__ = [
    "STAGES", "STATUSES", "SCHEMA", "SchemaError", "validate_table",
    "QC_VERSION", "DEFAULT_OUTLIER_P", "thresholds", "outlier_threshold", "scan_quality",
    "quality_fingerprint", "quality_task", "apply_quality_flags", "scan_rows",
    "apply_colour_quality", "colour_table",
    "draw_mesh", "fig_histograms", "fig_missing", "fig_landmarks", "fig_failures",
    "fig_model", "fig_thumbnail",
    "MAX_THUMBNAILS", "REPORT_VERSION", "report_fingerprint", "write_report", "default_report_path", "report_path", "report_outputs",
]
