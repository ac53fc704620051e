"""OccVLA: a vision-language-action driving model with implicit 3D occupancy supervision."""

__version__ = "0.1.0"
