"""Scan readers (a registry keyed by file extension) and folder loading.

>>> from engine.io import read_scan_file, read_folder
>>> scans = read_scan_file("scan.ply")            # list[Scan] (several for a multi-scan E57)
>>> result = read_folder("scans/")                 # FolderReadResult(scans, names, skipped, errors)
>>> result = read_folder("scans/", into=ScanSet.start())  # scans one at a time (engine.io.scan_source)
"""

from engine.io.registry import (
    FolderReadResult,
    ReaderFn,
    iter_scan_file,
    read_folder,
    read_scan_file,
    register_reader,
    registered_extensions,
)

__all__ = [
    "FolderReadResult",
    "ReaderFn",
    "iter_scan_file",
    "read_folder",
    "read_scan_file",
    "register_reader",
    "registered_extensions",
]
