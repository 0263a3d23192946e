"""cadrecon: photos or a posed video of a part -> a DeepCAD-style sketch-and-extrude program -> B-Rep -> STEP."""

__version__ = "0.1.0"
