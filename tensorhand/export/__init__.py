"""Exports for biomechanics tools: C3D (:mod:`.c3d`), OpenSim ``.mot``/``.trc`` (:mod:`.opensim`), and the
result-folder layer (:mod:`.result`, ``tensorhand export``)."""

from .c3d import write_c3d
from .opensim import write_mot, write_trc
from .result import (FORMATS, ExportData, export_data_from_engine, export_result, load_export_data, marker_centres,
                     markers_from_detections, output_names, parse_formats, write_export_files, write_exports)

__all__ = ["write_c3d", "write_mot", "write_trc", "FORMATS", "ExportData", "export_data_from_engine",
           "export_result", "load_export_data", "marker_centres", "markers_from_detections", "output_names",
           "parse_formats", "write_export_files", "write_exports"]
