"""OCT reconstruction: B-scan stack -> surface point cloud -> segmented cavity.

Stage 1 of the pipeline (paper section "Cavity reconstruction from OCT
B-scan"). ``io`` reads and validates the on-disk format
(``shared/spec/oct-scan-format.md``).
"""

from .io import (
    Cavity,
    Dataset,
    Scan,
    ScanFormatError,
    ScanMeta,
    read_dataset,
    read_scan,
    validate_scan,
    write_scan,
)

__all__ = [
    "Cavity",
    "Dataset",
    "Scan",
    "ScanFormatError",
    "ScanMeta",
    "read_dataset",
    "read_scan",
    "validate_scan",
    "write_scan",
]
