"""Wednesday engine: headless multiway point cloud registration.

Everything that computes lives here; the GUI package only shows and edits engine state. This package
never imports Qt, pyvista or ``wednesday_gui``.
"""

__version__ = "0.1.0"
