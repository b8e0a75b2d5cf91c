"""The application layer: what the CLI, the GUI and the Python API drive.

* :mod:`engine.app.pipeline`: the stages in order, their state, staleness and the user's edits;
* :mod:`engine.app.session`: one open folder or project, its undo history and its notices (the GUI's model);
* :mod:`engine.app.project`: ``.wedproj`` project files (SQLite);
* :mod:`engine.app.outputs`: the results folder (``poses.json``, ``graph.json``, ``summary.json``, ...);
* :mod:`engine.app.serialize`: JSON encoding of the stage results;
* :mod:`engine.app.evaluation`: scoring poses against a ground truth;
* :mod:`engine.app.georef`: georeferencing to control points.
"""
