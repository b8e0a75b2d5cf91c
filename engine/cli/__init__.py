"""The ``wednesday`` command line: :mod:`engine.cli.main` (align, resume, eval, export, ...),
:mod:`engine.cli.edit` (edge edits, hand alignment) and :mod:`engine.cli.georef` (control points)."""
