"""Built-in scene files (JSON), loaded with ``core.geometry.Scene.builtin(name)``."""
