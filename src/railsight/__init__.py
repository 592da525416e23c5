"""railsight: railway track mapping from a locomotive camera and GNSS."""

__version__ = "0.1.0"
