"""Wednesday desktop application (PySide6 + pyvistaqt). Shows and edits engine state only."""
