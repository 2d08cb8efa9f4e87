"""The export formats by name, with their file extensions (light: the CLI builds its parser
from it)."""

FORMATS = {"ply": ".ply", "splat": ".splat", "spz": ".spz", "las": ".las"}
